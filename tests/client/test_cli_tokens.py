"""Where ``nmp-client`` gets its tokens for an external server: --token, NMP_CLIENT_TOKEN, --signing-key."""

from __future__ import annotations

from pathlib import Path

import jwt
import pytest

from nmp.client.cli import _external_tokens, build_parser
from nmp.contract.tokens import generate_key_pair


def parse(*argv: str):
    return build_parser().parse_args(["fleet", "scene.json", "--server", "http://tiles", *argv])


def test_a_token_from_the_option_or_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NMP_CLIENT_TOKEN", raising=False)
    assert _external_tokens(parse()) is None  # nothing sent: for a server running with auth off
    assert _external_tokens(parse("--token", "t1"))("vehicle-03") == "t1"
    monkeypatch.setenv("NMP_CLIENT_TOKEN", "t2")
    assert _external_tokens(parse())("vehicle-03") == "t2"
    assert _external_tokens(parse("--token", "t1"))("vehicle-03") == "t1"  # the option wins


def test_a_signing_key_mints_one_token_per_vehicle(tmp_path: Path) -> None:
    private, public = generate_key_pair()
    (tmp_path / "key.pem").write_bytes(private)
    token_for = _external_tokens(parse("--signing-key", str(tmp_path / "key.pem")))
    claims = [jwt.decode(token_for(w), public, algorithms=["EdDSA"], audience="nmp-tile-service") for w in ("a", "b")]
    assert [(c["sub"], c["scope"]) for c in claims] == [("a", "write"), ("b", "write")]
    with pytest.raises(SystemExit):  # one or the other
        parse("--token", "t", "--signing-key", "k")
