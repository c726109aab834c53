"""Tokens for tests: one Ed25519 key pair per test process, and the settings that trust it.

An app built with ``ServerSettings(**auth_settings(tmp_path / "revoked.json"), ...)`` accepts
the tokens of :func:`token`; :func:`bearer` gives them as an ``Authorization`` header.
"""

from __future__ import annotations

from pathlib import Path

from nmp.contract.tokens import generate_key_pair, mint_token

TEST_SIGNING_KEY, TEST_PUBLIC_KEY = generate_key_pair()


def auth_settings(revocations_file: Path) -> dict:
    """``ServerSettings`` fields: verify with the test key, keep revocations in ``revocations_file``."""
    return {"auth_public_key": TEST_PUBLIC_KEY.decode(), "auth_revocations_file": revocations_file}


def token(subject: str = "test-admin", scope: str = "admin", *, ttl_s: float = 3600, **kw) -> str:
    return mint_token(TEST_SIGNING_KEY, subject=subject, scopes=scope, ttl_s=ttl_s, **kw).token


def bearer(subject: str = "test-admin", scope: str = "admin", **kw) -> dict[str, str]:
    """An ``Authorization`` header with a fresh test token."""
    return {"Authorization": f"Bearer {token(subject, scope, **kw)}"}
