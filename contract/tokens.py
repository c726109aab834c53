"""Bearer tokens of the tile service: signed JWTs (RFC 7519) with an Ed25519 key (``alg: EdDSA``, RFC 8037).

The format is part of the contract because two parts mint tokens: the operator's ``nmp-server token
issue`` and the client's embedded server (``client/embedded.py``), which must not import the server.
Only the server verifies them (``server/auth.py``).  A token::

    header   {"alg": "EdDSA", "typ": "JWT", "kid": "<key id>"}
    payload  {"iss": "nmp-server", "aud": "nmp-tile-service", "sub": "vehicle-07",
              "scope": "write", "jti": "<32 hex>", "iat": 1797335824.987, "exp": 1799927824.987}

``scope`` is space-separated (RFC 9068) from :data:`SCOPES`; each scope implies the ones before it
(``admin`` ⊃ ``write`` ⊃ ``read``).  ``iat`` keeps millisecond precision (a NumericDate may be
non-integer), rounded down, because a subject's revocation voids the tokens issued before it.
"""

from __future__ import annotations

import hashlib
import math
import re
import time
import uuid
from dataclasses import dataclass

import jwt
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

ALGORITHM = "EdDSA"
ISSUER = "nmp-server"
DEFAULT_AUDIENCE = "nmp-tile-service"
SCOPES = ("read", "write", "admin")  # in order: each implies the ones before it
# Writers the server itself records (an operator's undo); no token may carry such a subject.
RESERVED_SUBJECT_PREFIX = "quarantine:"
MAX_SUBJECT = 255

_DURATION = re.compile(r"^(\d+(?:\.\d+)?)\s*([smhdw]?)$")
_UNIT_S = {"": 1, "s": 1, "m": 60, "h": 3600, "d": 86400, "w": 7 * 86400}


class TokenFormatError(ValueError):
    """A subject, scope, duration or key that cannot go into a token."""


@dataclass(frozen=True)
class IssuedToken:
    """A minted token and the claims it carries (what an operator needs to revoke it later)."""

    token: str
    subject: str
    scopes: tuple[str, ...]
    jti: str
    issued_at: float  # unix seconds
    expires_at: float


def check_subject(subject: str) -> str:
    """A token subject (the writer id the commit log records): 1–255 printable ASCII, not reserved."""
    if not subject or len(subject) > MAX_SUBJECT or not (subject.isascii() and subject.isprintable()):
        raise TokenFormatError(f"a subject must be 1 to {MAX_SUBJECT} printable ASCII characters, got {subject!r}")
    if subject != subject.strip() or subject.startswith(RESERVED_SUBJECT_PREFIX):
        raise TokenFormatError(f"subject {subject!r} is reserved or has surrounding spaces")
    return subject


def parse_scopes(text: str | list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """``"write"`` / ``"read write"`` / ``["admin"]`` → the scopes, checked and ordered."""
    names = text.split() if isinstance(text, str) else list(text)
    unknown = [n for n in names if n not in SCOPES]
    if not names or unknown:
        raise TokenFormatError(f"scopes must be some of {', '.join(SCOPES)}, got {text!r}")
    return tuple(s for s in SCOPES if s in names)


def implied_scopes(scopes: tuple[str, ...]) -> frozenset[str]:
    """Every scope a token with ``scopes`` holds: ``admin`` ⊃ ``write`` ⊃ ``read``."""
    top = max((SCOPES.index(s) for s in scopes), default=-1)
    return frozenset(SCOPES[: top + 1])


def parse_duration(text: str) -> float:
    """``"3600"``, ``"90s"``, ``"15m"``, ``"12h"``, ``"30d"``, ``"2w"`` → seconds (> 0)."""
    m = _DURATION.match(text.strip().lower())
    if not m or float(m.group(1)) <= 0:
        raise TokenFormatError(f"a duration is a positive number with an optional unit s, m, h, d or w, got {text!r}")
    return float(m.group(1)) * _UNIT_S[m.group(2)]


def generate_key_pair() -> tuple[bytes, bytes]:
    """A fresh Ed25519 key pair as PEM: ``(private PKCS#8, public SubjectPublicKeyInfo)``."""
    private = Ed25519PrivateKey.generate()
    return private_pem(private), public_pem(private.public_key())


def private_pem(key: Ed25519PrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def public_pem(key: Ed25519PublicKey) -> bytes:
    return key.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)


def load_private_key(pem: bytes) -> Ed25519PrivateKey:
    try:
        key = serialization.load_pem_private_key(pem, password=None)
    except (ValueError, TypeError) as exc:
        raise TokenFormatError(f"not an unencrypted PEM private key: {exc}") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise TokenFormatError(f"the signing key must be Ed25519, got {type(key).__name__}")
    return key


def key_id(public: Ed25519PublicKey) -> str:
    """The ``kid`` of a public key: 16 hex digits of the SHA-256 of its raw 32 bytes."""
    raw = public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:16]


def mint_token(
    private_key_pem: bytes,
    *,
    subject: str,
    scopes: str | tuple[str, ...] = "write",
    ttl_s: float = 30 * 86400,
    audience: str = DEFAULT_AUDIENCE,
    now: float | None = None,
) -> IssuedToken:
    """Sign a token for ``subject`` with ``scopes``, valid for ``ttl_s`` seconds from ``now``."""
    check_subject(subject)
    scope = parse_scopes(scopes)
    if not ttl_s > 0:
        raise TokenFormatError(f"a token's lifetime must be positive, got {ttl_s}")
    key = load_private_key(private_key_pem)
    issued = math.floor((time.time() if now is None else now) * 1000) / 1000  # down: never after the truth
    claims = {
        "iss": ISSUER,
        "aud": audience,
        "sub": subject,
        "scope": " ".join(scope),
        "jti": uuid.uuid4().hex,
        "iat": issued,
        "exp": round(issued + ttl_s, 3),
    }
    token = jwt.encode(claims, key, algorithm=ALGORITHM, headers={"kid": key_id(key.public_key())})
    return IssuedToken(token, subject, scope, claims["jti"], issued, claims["exp"])
