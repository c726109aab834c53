"""Who may read and write: bearer tokens (signed JWTs, ``contract/tokens.py``), scopes, revocations.

Every replica verifies a token on its own — the signature with the configured Ed25519 public
key(s), then audience, issuer, expiry — so there is no session store to share.  The one piece of
shared state is the revocation list, a small JSON file that every replica re-reads when it
changes (:class:`RevocationList`; docs/api.md "Authentication" says why a file).

Access levels, one per route (``tests/server/test_auth.py`` checks every ``/v1`` route has one):

* :func:`read_access` — with ``auth_reads = "token"`` a token with ``read`` scope; with ``"open"``
  none, but a token that *is* sent must be valid (a garbage ``Authorization`` is always 401).
* :func:`write_access` — refuses browser-made requests (a foreign ``Origin``: 403; a CORS-simple
  or missing ``Content-Type``: 415), then requires ``write`` scope.  The commit log's writer is the
  token's subject (:func:`server.deps.writer_id`).
* :func:`admin_access` — as a write, with ``admin`` scope.

With ``auth = false`` (local development only) no token is needed or checked and the writer is
the client's ``X-NMP-Writer`` header; the Origin and Content-Type checks still apply.
"""

from __future__ import annotations

import fcntl
import logging
import math
import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Annotated, Protocol
from urllib.parse import urlsplit

import jwt
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
from fastapi import Depends, Request, Security
from fastapi.security import HTTPBearer

from nmp.contract.api import ErrorBody, Revocations, RevokedSubject, RevokedToken
from nmp.contract.tokens import (
    ALGORITHM,
    ISSUER,
    RESERVED_SUBJECT_PREFIX,
    TokenFormatError,
    check_subject,
    generate_key_pair,
    implied_scopes,
    key_id,
    load_private_key,
    parse_scopes,
    public_pem,
)
from nmp.server.errors import Forbidden, RateLimited, Unauthorized, UnsupportedMediaType
from nmp.server.settings import ServerSettings
from nmp.server.storage.base import WriteAuthority

log = logging.getLogger(__name__)

AUTH_DIRNAME = "_nmp_auth"  # in the store directory; not a valid map id, so no map can collide with it
SIGNING_KEY_FILENAME = "signing-key.pem"
PUBLIC_KEY_FILENAME = "signing-key.pub.pem"
REVOCATIONS_FILENAME = "revoked.json"
# What a web page may send cross-origin without a CORS preflight (the Fetch standard's
# "CORS-safelisted" request content types); a write must not look like one.
_SIMPLE_MEDIA_TYPES = {"text/plain", "application/x-www-form-urlencoded", "multipart/form-data"}


@dataclass(frozen=True)
class Principal:
    """Who sent a request, from a verified token."""

    subject: str
    scopes: frozenset[str]  # implied ones included: a write token also holds "read"
    jti: str
    issued_at: float
    expires_at: float

    def has(self, scope: str) -> bool:
        return scope in self.scopes


# -- keys ------------------------------------------------------------------------------------------


def auth_dir(settings: ServerSettings) -> Path:
    """Where a generated key pair and the default revocation list live."""
    return settings.auth_dir or settings.store / AUTH_DIRNAME


def revocations_path(settings: ServerSettings) -> Path:
    return settings.auth_revocations_file or auth_dir(settings) / REVOCATIONS_FILENAME


def parse_public_keys(pem: bytes) -> dict[str, Ed25519PublicKey]:
    """Every Ed25519 public key in a PEM text (several blocks: key rotation), by key id."""
    keys: dict[str, Ed25519PublicKey] = {}
    marker = b"-----END PUBLIC KEY-----"
    for block in pem.split(marker)[:-1]:
        try:
            key = serialization.load_pem_public_key(block.strip() + b"\n" + marker + b"\n")
        except ValueError as exc:
            raise TokenFormatError(f"not a PEM public key: {exc}") from None
        if not isinstance(key, Ed25519PublicKey):
            raise TokenFormatError(f"token keys must be Ed25519, got {type(key).__name__}")
        keys[key_id(key)] = key
    if not keys:
        raise TokenFormatError("no PEM public key ('-----BEGIN PUBLIC KEY-----') found")
    return keys


def write_private_key(path: Path, pem: bytes, *, exclusive: bool = True) -> bool:
    """Write a private key readable by its owner only; with ``exclusive`` never replace one (False if it exists)."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, pem)
        os.fsync(fd)
    finally:
        os.close(fd)
    try:
        if exclusive:
            try:
                os.link(tmp, path)  # atomic and fails if it exists: two replicas starting at once agree on one key
            except FileExistsError:
                return False
        else:
            os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return True


def write_public_key(path: Path, pem: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(pem)
    os.replace(tmp, path)


def ensure_signing_key(directory: Path) -> bytes:
    """The private key in ``directory``, generated (with its public key beside it) if there is none yet."""
    path = directory / SIGNING_KEY_FILENAME
    if not path.exists():
        private, _ = generate_key_pair()
        if write_private_key(path, private):
            log.warning("generated a token signing key pair in %s", directory)
    pem = path.read_bytes()
    public = public_pem(load_private_key(pem).public_key())
    pub_path = directory / PUBLIC_KEY_FILENAME
    if not pub_path.exists() or pub_path.read_bytes() != public:
        write_public_key(pub_path, public)
    return pem


def configured_public_keys(settings: ServerSettings) -> tuple[dict[str, Ed25519PublicKey], str]:
    """The verification keys and where they came from; generates a key pair when none is configured."""
    if settings.auth_public_key or settings.auth_public_key_file:
        pem = b""
        sources = []
        if settings.auth_public_key:
            pem += settings.auth_public_key.encode() + b"\n"
            sources.append("NMP_SERVER_AUTH_PUBLIC_KEY")
        if settings.auth_public_key_file:
            pem += settings.auth_public_key_file.read_bytes()
            sources.append(str(settings.auth_public_key_file))
        return parse_public_keys(pem), " + ".join(sources)
    directory = auth_dir(settings)
    private = ensure_signing_key(directory)
    public = load_private_key(private).public_key()
    return {key_id(public): public}, str(directory / PUBLIC_KEY_FILENAME)


def signing_key_for(settings: ServerSettings, key_file: Path | None) -> bytes:
    """The private key an operator signs with: ``key_file``, else the store's (generated if missing)."""
    if key_file is not None:
        return key_file.read_bytes()
    return ensure_signing_key(auth_dir(settings))


# -- revocations -----------------------------------------------------------------------------------


class RevocationList:
    """Revoked token ids and subjects, kept in a JSON file that every replica reads.

    Reads are cheap: the file is re-read only when its ``stat`` changes, and ``stat`` is called at
    most once per ``reload_interval_s``, so a revocation takes effect on other replicas within
    that interval.  Writes (the CLI, the admin endpoint) hold an ``flock`` on a side file, then
    replace the file atomically.  A subject revocation voids every token of that subject *issued*
    before it (and within the clock-skew allowance after it); tokens issued later (a re-enrolled
    vehicle) are valid.
    """

    def __init__(self, path: Path, *, reload_interval_s: float = 1.0) -> None:
        self.path = path
        self.reload_interval_s = reload_interval_s
        self._lock = threading.Lock()
        self._stamp: tuple[int, int, int] | None = None
        self._checked = -math.inf
        self._tokens: dict[str, RevokedToken] = {}
        self._subjects: dict[str, RevokedSubject] = {}
        self._load()

    def _file_stamp(self) -> tuple[int, int, int] | None:
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return None
        return st.st_ino, st.st_mtime_ns, st.st_size

    def _load(self) -> None:
        stamp = self._file_stamp()
        doc = self._read() if stamp is not None else Revocations()
        self._tokens = {t.jti: t for t in doc.tokens}
        self._subjects = {s.subject: s for s in doc.subjects}
        self._stamp = stamp

    def _read(self) -> Revocations:
        try:
            return Revocations.model_validate_json(self.path.read_bytes())
        except FileNotFoundError:
            return Revocations()
        except ValueError as exc:
            # Failing open here would let every revoked token back in: refuse to start / keep the old list.
            raise RuntimeError(f"revocation list {self.path} is unreadable: {exc}") from exc

    def refresh(self, *, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._checked < self.reload_interval_s:
            return
        with self._lock:
            self._checked = now
            if self._file_stamp() != self._stamp:
                try:
                    self._load()
                except RuntimeError as exc:
                    log.error("%s; keeping the previous list", exc)

    def revoked(self, principal: Principal, *, skew_s: float = 0.0) -> str | None:
        """Why the token is revoked, or None.

        A subject's revocation also voids tokens issued up to ``skew_s`` after it: the clock of the
        machine that issued a token may run ahead of the one that revoked (fail closed; a re-enrolled
        vehicle gets its new token after that).
        """
        self.refresh()
        return _why_revoked(self._tokens, self._subjects, principal, skew_s)

    def revoked_now(self, principal: Principal, *, skew_s: float = 0.0) -> str | None:
        """As :meth:`revoked`, after a fresh look at the file (a ``stat``): where a write commits."""
        self.refresh(force=True)
        return self.revoked(principal, skew_s=skew_s)

    def snapshot(self) -> Revocations:
        self.refresh(force=True)
        return Revocations(tokens=list(self._tokens.values()), subjects=list(self._subjects.values()))

    @contextmanager
    def _editing(self) -> Iterator[Revocations]:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path.with_name(self.path.name + ".lock"), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            doc = self._read()
            yield doc
            now = time.time()
            # A revoked token that has expired anyway needs no entry any more.
            doc.tokens = [t for t in doc.tokens if t.expires_at is None or t.expires_at > now - 86400]
            tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
            with open(tmp, "w") as f:
                f.write(doc.model_dump_json(indent=2))
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
            dir_fd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
        self.refresh(force=True)

    def revoke_token(self, jti: str, *, expires_at: float | None = None, reason: str | None = None) -> RevokedToken:
        entry = RevokedToken(jti=jti, expires_at=expires_at, revoked_at=time.time(), reason=reason)
        with self._editing() as doc:
            doc.tokens = [t for t in doc.tokens if t.jti != jti] + [entry]
        return entry

    def revoke_subject(self, subject: str, *, reason: str | None = None) -> RevokedSubject:
        entry = RevokedSubject(subject=subject, before=time.time(), reason=reason)
        with self._editing() as doc:
            doc.subjects = [s for s in doc.subjects if s.subject != subject] + [entry]
        return entry


def _why_revoked(
    tokens: dict[str, RevokedToken], subjects: dict[str, RevokedSubject], principal: Principal, skew_s: float
) -> str | None:
    token = tokens.get(principal.jti)
    if token is not None:
        return f"token {principal.jti} was revoked" + (f" ({token.reason})" if token.reason else "")
    subject = subjects.get(principal.subject)
    if subject is not None and principal.issued_at <= subject.before + skew_s:
        return f"tokens of {principal.subject!r} issued before {subject.before:.3f} were revoked" + (
            f" ({subject.reason})" if subject.reason else ""
        )
    return None


class RevocationBackend(Protocol):
    """A store that keeps revocations in its shared database (S3 + PostgreSQL: every replica's)."""

    def load_revocations(self) -> Revocations: ...

    def add_revoked_token(self, entry: RevokedToken) -> None: ...

    def add_revoked_subject(self, entry: RevokedSubject) -> None: ...


class SharedRevocationList:
    """Revocations in the store's shared database, so that one made through any replica holds on all.

    Requests check a copy in memory (never a query on the event loop); a background thread reads
    the table again every ``reload_interval_s`` (0.5 s), so another replica's revocation holds here
    within a second, and the store checks the table itself in each write's commit transaction.  A
    revocation file (the one :class:`RevocationList` reads, e.g. edited by ``nmp-server token
    revoke``) still counts as well: a token either revokes is void.  New revocations go to the database.
    """

    def __init__(
        self, backend: RevocationBackend, *, file: RevocationList | None = None, reload_interval_s: float = 0.5
    ) -> None:
        self.backend = backend
        self.file = file
        self.path = "the store's database" + (f" and {file.path}" if file is not None else "")
        self.reload_interval_s = reload_interval_s
        self._tokens: dict[str, RevokedToken] = {}
        self._subjects: dict[str, RevokedSubject] = {}
        self._failing = False
        self._load()  # at start a failure is fatal: never serve without the list
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, name="nmp-revocations", daemon=True)
        self._thread.start()

    def _load(self) -> None:
        doc = self.backend.load_revocations()
        self._tokens = {t.jti: t for t in doc.tokens}
        self._subjects = {s.subject: s for s in doc.subjects}

    def _poll(self) -> None:
        while not self._stop.wait(self.reload_interval_s):
            self.refresh(force=True)

    def refresh(self, *, force: bool = False) -> None:
        if not force:
            return  # the background thread keeps the copy fresh
        try:
            self._load()
        except Exception as exc:  # the database is down: keep the previous list (writes fail there anyway)
            if not self._failing:
                log.warning("reading the revocations from the database failed; keeping the previous list: %s", exc)
            self._failing = True
            return
        self._failing = False

    def close(self) -> None:
        self._stop.set()

    def revoked(self, principal: Principal, *, skew_s: float = 0.0) -> str | None:
        why = _why_revoked(self._tokens, self._subjects, principal, skew_s)
        if why is None and self.file is not None:
            why = self.file.revoked(principal, skew_s=skew_s)
        return why

    def revoked_now(self, principal: Principal, *, skew_s: float = 0.0) -> str | None:
        # The commit transaction reads the table itself (S3PostgresTileStore._commit); the copy and the file here.
        if self.file is not None:
            self.file.refresh(force=True)
        return self.revoked(principal, skew_s=skew_s)

    def snapshot(self) -> Revocations:
        self._load()
        theirs = self.file.snapshot() if self.file is not None else Revocations()
        tokens = {t.jti: t for t in theirs.tokens} | self._tokens
        subjects = {s.subject: s for s in theirs.subjects} | self._subjects
        return Revocations(tokens=list(tokens.values()), subjects=list(subjects.values()))

    def revoke_token(self, jti: str, *, expires_at: float | None = None, reason: str | None = None) -> RevokedToken:
        entry = RevokedToken(jti=jti, expires_at=expires_at, revoked_at=time.time(), reason=reason)
        self.backend.add_revoked_token(entry)
        self._tokens[jti] = entry  # at once here; the others within reload_interval_s
        return entry

    def revoke_subject(self, subject: str, *, reason: str | None = None) -> RevokedSubject:
        entry = RevokedSubject(subject=subject, before=time.time(), reason=reason)
        self.backend.add_revoked_subject(entry)
        self._subjects[subject] = entry
        return entry


# -- verification ----------------------------------------------------------------------------------


class _RateLimiter:
    """A token bucket per subject: ``rate`` writes per second, bursts of ``burst``."""

    def __init__(self, rate: float, burst: int) -> None:
        self.rate, self.burst = rate, max(1, burst)
        self._buckets: dict[str, tuple[float, float]] = {}  # subject → (tokens, last refill)

    def take(self, subject: str) -> float:
        """0 if allowed now, else the seconds until the next write would be."""
        now = time.monotonic()
        tokens, last = self._buckets.get(subject, (float(self.burst), now))
        tokens = min(self.burst, tokens + (now - last) * self.rate)
        if tokens < 1:
            self._buckets[subject] = (tokens, now)
            return (1 - tokens) / self.rate
        self._buckets[subject] = (tokens - 1, now)
        return 0.0


class Authenticator:
    """Verifies bearer tokens for one app; built from the settings by :func:`load_authenticator`."""

    def __init__(
        self,
        *,
        enabled: bool,
        keys: dict[str, Ed25519PublicKey] | None = None,
        revocations: RevocationList | SharedRevocationList | None = None,
        reads: str = "token",
        audience: str = "nmp-tile-service",
        leeway_s: float = 30.0,
        cors_origins: tuple[str, ...] = (),
        rate_limit: _RateLimiter | None = None,
        key_source: str = "",
    ) -> None:
        if enabled and not (keys and revocations):
            raise ValueError("token authentication needs public keys and a revocation list")
        self.enabled = enabled
        self.keys = keys or {}
        self.revocations = revocations
        self.reads = reads
        self.audience = audience
        self.leeway_s = leeway_s
        self.cors_origins = cors_origins
        self.rate_limit = rate_limit
        self.key_source = key_source

    def describe(self) -> str:
        if not self.enabled:
            return "auth OFF: anyone who reaches this port may read and write (NMP_SERVER_AUTH=false)"
        assert self.revocations is not None
        return (
            f"auth: bearer tokens ({len(self.keys)} key(s) from {self.key_source}; reads {self.reads}; "
            f"revocations {self.revocations.path})"
        )

    def authenticate(self, authorization: str | None) -> Principal | None:
        """The principal of an ``Authorization: Bearer`` header; None when absent; 401 when not valid."""
        if authorization is None or not self.enabled:
            return None
        scheme, _, token = authorization.strip().partition(" ")
        token = token.strip()
        if scheme.lower() != "bearer" or not token or " " in token:
            raise Unauthorized("the Authorization header must be 'Bearer <token>'")
        try:
            kid = jwt.get_unverified_header(token).get("kid")
            candidates = [self.keys[kid]] if kid in self.keys else list(self.keys.values())
            claims = None
            for key in candidates:
                try:
                    claims = jwt.decode(
                        token,
                        key,
                        algorithms=[ALGORITHM],  # pinned: no "none", no HMAC with the public key as secret
                        audience=self.audience,
                        issuer=ISSUER,
                        leeway=self.leeway_s,
                        options={"require": ["exp", "iat", "sub", "jti", "scope", "aud", "iss"]},
                    )
                    break
                except jwt.InvalidSignatureError:
                    continue
            if claims is None:
                raise Unauthorized("the token's signature does not verify with this server's keys")
            subject = check_subject(claims["sub"]) if isinstance(claims["sub"], str) else None
            if subject is None or not isinstance(claims["scope"], str) or not isinstance(claims["jti"], str):
                raise Unauthorized("the token's claims are malformed")
            principal = Principal(
                subject=subject,
                scopes=implied_scopes(parse_scopes(claims["scope"])),
                jti=claims["jti"],
                issued_at=float(claims["iat"]),
                expires_at=float(claims["exp"]),
            )
        except jwt.ExpiredSignatureError:
            raise Unauthorized("the token has expired: get a new one (nmp-server token issue)") from None
        except (jwt.InvalidTokenError, TokenFormatError, TypeError, ValueError) as exc:
            raise Unauthorized(f"the token is not valid: {exc}") from None
        assert self.revocations is not None
        why = self.revocations.revoked(principal, skew_s=self.leeway_s)
        if why is not None:
            raise Unauthorized(why)
        return principal

    def share_revocations(self, store: object) -> None:
        """Keep revocations in ``store``'s shared database when it has one (S3 + PostgreSQL); blocking."""
        backend = getattr(store, "revocation_backend", lambda: None)()
        if not self.enabled or backend is None or isinstance(self.revocations, SharedRevocationList):
            return
        assert isinstance(self.revocations, RevocationList)
        self.revocations = SharedRevocationList(backend, file=self.revocations)
        log.info("revocations: in the store's database (and %s)", self.revocations.file.path)

    def close(self) -> None:
        if isinstance(self.revocations, SharedRevocationList):
            self.revocations.close()

    def authority(self, principal: Principal) -> WriteAuthority:
        """What a write carries to the store, so that its token is checked again where it commits."""
        return WriteAuthority(
            subject=principal.subject,
            jti=principal.jti,
            issued_at=principal.issued_at,
            skew_s=self.leeway_s,
            check=partial(self.recheck, principal),
        )

    def recheck(self, principal: Principal) -> None:
        """401 if the token expired or was revoked since the request began (called with the tile locked)."""
        if time.time() > principal.expires_at + self.leeway_s:
            raise Unauthorized("the token expired before the write could commit: nothing was stored")
        assert self.revocations is not None
        why = self.revocations.revoked_now(principal, skew_s=self.leeway_s)
        if why is not None:
            raise Unauthorized(f"{why}, before the write could commit: nothing was stored")

    def require(self, principal: Principal | None, scope: str) -> None:
        if principal is None:
            raise Unauthorized(f"this request needs a bearer token with {scope!r} scope", error=None)
        if not principal.has(scope):
            raise Forbidden(
                f"the token of {principal.subject!r} lacks {scope!r} scope", code="insufficient_scope", scope=scope
            )

    def check_browser_origin(self, request: Request) -> None:
        """403 for a write that a web page of another origin made (native clients send no Origin)."""
        origin = request.headers.get("origin")
        if origin is None or origin in self.cors_origins:
            return
        parts = urlsplit(origin)
        host = request.headers.get("host")
        if parts.scheme in ("http", "https") and host and parts.netloc.lower() == host.lower():
            return  # same origin, e.g. the server's own /docs page
        raise Forbidden(f"writes from a web page of origin {origin!r} are refused", code="forbidden_origin")


def load_authenticator(settings: ServerSettings) -> Authenticator:
    """The authenticator the settings describe (reads or generates keys; blocking, call it off the loop)."""
    if not settings.auth:
        auth = Authenticator(enabled=False, cors_origins=tuple(settings.cors_origins))
    else:
        keys, source = configured_public_keys(settings)
        rate = settings.rate_limit_writes_per_s
        auth = Authenticator(
            enabled=True,
            keys=keys,
            revocations=RevocationList(revocations_path(settings)),
            reads=settings.auth_reads,
            audience=settings.auth_audience,
            leeway_s=settings.auth_leeway_s,
            cors_origins=tuple(settings.cors_origins),
            rate_limit=_RateLimiter(rate, settings.rate_limit_burst) if rate > 0 else None,
            key_source=source,
        )
    (log.info if auth.enabled else log.warning)(auth.describe())
    return auth


# -- dependencies of the routes --------------------------------------------------------------------

# For the OpenAPI document only (the "Authorize" button of /docs); the header is parsed below.
_bearer = HTTPBearer(auto_error=False, description="a token from `nmp-server token issue` (docs/api.md)")


async def get_authenticator(request: Request) -> Authenticator:
    return request.app.state.auth


AuthenticatorDep = Annotated[Authenticator, Depends(get_authenticator)]


async def authenticate(
    request: Request, auth: AuthenticatorDep, _doc: Annotated[object, Security(_bearer)]
) -> Principal | None:
    """The request's principal (None without a token); 401 for a token that is not valid. Cached per request."""
    return auth.authenticate(request.headers.get("authorization"))


PrincipalDep = Annotated[Principal | None, Depends(authenticate)]


async def read_access(auth: AuthenticatorDep, principal: PrincipalDep) -> Principal | None:
    if auth.enabled and auth.reads == "token":
        auth.require(principal, "read")
    return principal


def _check_write(request: Request, auth: Authenticator, principal: Principal | None, scope: str) -> None:
    auth.check_browser_origin(request)
    if auth.enabled:
        auth.require(principal, scope)
    if request.method in ("GET", "HEAD"):
        return  # an admin read: no body
    content_type = request.headers.get("content-type")
    media = (content_type or "").split(";", 1)[0].strip().lower()
    if not media or media in _SIMPLE_MEDIA_TYPES:
        # A web page can send these cross-origin without a preflight; no client of ours does.
        raise UnsupportedMediaType(
            "a write needs its own Content-Type (application/octet-stream, the batch or JSON type),"
            f" got {content_type!r}"
        )
    if auth.rate_limit is not None and principal is not None:
        wait = auth.rate_limit.take(principal.subject)
        if wait > 0:
            raise RateLimited(f"too many writes from {principal.subject!r}", retry_after_s=wait)


async def write_access(request: Request, auth: AuthenticatorDep, principal: PrincipalDep) -> Principal | None:
    _check_write(request, auth, principal, "write")
    return principal


async def admin_access(request: Request, auth: AuthenticatorDep, principal: PrincipalDep) -> Principal | None:
    _check_write(request, auth, principal, "admin")
    return principal


ReadAccess = Depends(read_access)
WriteAccess = Depends(write_access)
AdminAccess = Depends(admin_access)
WritePrincipalDep = Annotated[Principal | None, WriteAccess]
AdminPrincipalDep = Annotated[Principal | None, AdminAccess]


def operator_name(operator: str) -> str:
    """The writer id of an operator's restoring commits, e.g. ``quarantine:alice``."""
    return f"{RESERVED_SUBJECT_PREFIX}{operator}"


# The answers every protected route may give, for the OpenAPI document.
AUTH_ERRORS: dict[int | str, dict] = {
    401: {"model": ErrorBody, "description": "no token, or one that is malformed, forged, expired or revoked"},
    403: {"model": ErrorBody, "description": "the token lacks the scope, or a write from a foreign web origin"},
}
