"""The operator's commands of ``nmp-server``: ``keygen``, ``token issue|revoke|revoked``, ``quarantine``.

They parse and delegate (server/auth.py, server/quarantine.py); ``nmp-server`` without one of
these words serves (server/cli.py).  Settings come from the same ``NMP_SERVER_*`` environment.
"""

from __future__ import annotations

import argparse
import getpass
import json
import re
import sys
import time
from pathlib import Path

import httpx
import jwt

from nmp.contract.api import QUARANTINE_PATH, QuarantineReport, QuarantineRequest
from nmp.contract.tokens import (
    SCOPES,
    TokenFormatError,
    check_subject,
    generate_key_pair,
    key_id,
    load_private_key,
    mint_token,
    parse_duration,
)
from nmp.server.auth import (
    PUBLIC_KEY_FILENAME,
    SIGNING_KEY_FILENAME,
    RevocationList,
    SharedRevocationList,
    auth_dir,
    configured_public_keys,
    operator_name,
    revocations_path,
    write_private_key,
    write_public_key,
)
from nmp.server.errors import NmpServerError
from nmp.server.settings import ServerSettings

COMMANDS = ("keygen", "token", "quarantine")
_JTI = re.compile(r"^[0-9a-f]{32}$")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="nmp-server",
        description="Operator commands: keys, tokens, and quarantining a writer (docs/api.md#authentication).",
    )
    sub = p.add_subparsers(dest="command", required=True)

    def store_options(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--store", type=Path, help="store directory (default: NMP_SERVER_STORE or .nmp/store)")
        sp.add_argument("--auth-dir", type=Path, help="key and revocation folder (default: <store>/_nmp_auth)")
        sp.add_argument("--revocations-file", type=Path, help="the revocation list (default: <auth-dir>/revoked.json)")

    k = sub.add_parser("keygen", help="write a new Ed25519 key pair for signing tokens")
    k.add_argument("--out", type=Path, required=True, help="folder for signing-key.pem (0600) and signing-key.pub.pem")
    k.add_argument("--force", action="store_true", help="replace an existing key (every token it signed stops working)")
    k.set_defaults(func=cmd_keygen)

    t = sub.add_parser("token", help="issue or revoke bearer tokens")
    tsub = t.add_subparsers(dest="token_command", required=True)
    ti = tsub.add_parser("issue", help="sign a token and print it")
    ti.add_argument("--subject", required=True, help="who holds it, e.g. vehicle-07: the writer the commit log records")
    ti.add_argument(
        "--scope",
        default="write",
        help=f"one or more of {', '.join(SCOPES)} (each implies the ones before it); default: %(default)s",
    )
    ti.add_argument("--ttl", default="30d", help="lifetime, e.g. 3600, 15m, 12h, 30d, 2w; default: %(default)s")
    ti.add_argument("--key", type=Path, help="private key from keygen (default: the store's, generated if missing)")
    ti.add_argument("--audience", help="the 'aud' claim (default: NMP_SERVER_AUTH_AUDIENCE or nmp-tile-service)")
    ti.add_argument("--json", action="store_true", help="print token, jti, subject, scopes and expiry as JSON")
    store_options(ti)
    ti.set_defaults(func=cmd_token_issue)
    tr = tsub.add_parser("revoke", help="revoke one token or every token issued so far to a subject")
    tr.add_argument("target", help="a token, its jti (32 hex digits), or a subject")
    kind = tr.add_mutually_exclusive_group()
    kind.add_argument("--jti", action="store_true", help="TARGET is a token id")
    kind.add_argument("--subject", action="store_true", help="TARGET is a subject: all its tokens issued until now")
    tr.add_argument("--reason", help="recorded with the entry")
    store_options(tr)
    tr.set_defaults(func=cmd_token_revoke)
    tl = tsub.add_parser("revoked", help="print the revocation list")
    store_options(tl)
    tl.set_defaults(func=cmd_token_revoked)

    q = sub.add_parser(
        "quarantine",
        help="revoke a writer's tokens and restore the tiles it wrote last",
        description="Revoke SUBJECT's tokens, list its commits, and restore (as new commits by quarantine:OPERATOR)"
        " every tile whose latest commits are its to the version before them. Tiles that other writers built on"
        " are reported, not changed. With --server the running server does it (admin token); without, the store"
        " is opened directly (the server must be stopped).",
    )
    q.add_argument("--subject", required=True, help="the writer to quarantine, e.g. vehicle-07")
    q.add_argument("--server", help="base URL of a running server (else: open --store directly)")
    q.add_argument("--token", help="an admin token for --server (default: mint one with --key or the store's key)")
    q.add_argument("--key", type=Path, help="private key to mint that admin token with")
    q.add_argument("--map", action="append", dest="maps", help="only this map (repeatable; default: every map)")
    q.add_argument("--dry-run", action="store_true", help="report what would be restored; change and revoke nothing")
    q.add_argument("--no-revoke", action="store_true", help="restore without revoking the subject's tokens")
    q.add_argument("--operator", help="who runs it, recorded as writer quarantine:OPERATOR (default: your user name)")
    q.add_argument("--reason", help="recorded with the revocation")
    q.add_argument("--out", type=Path, help="write the JSON report here (default: stdout)")
    store_options(q)
    q.set_defaults(func=cmd_quarantine)
    return p


def _settings(args: argparse.Namespace) -> ServerSettings:
    given = {
        "store": getattr(args, "store", None),
        "auth_dir": getattr(args, "auth_dir", None),
        "auth_revocations_file": getattr(args, "revocations_file", None),
    }
    return ServerSettings(**{k: v for k, v in given.items() if v is not None})


def _signing_key(settings: ServerSettings, key_file: Path | None) -> bytes:
    """The private key to sign with: ``key_file``, else the store's; read only, never created.

    Key material is made by ``nmp-server keygen`` and by the first start of a server on a store,
    nowhere else: a command pointed at the wrong store must fail, not mint a key no server knows.
    Refused if the server is configured with public keys that do not match it.
    """
    configured = bool(settings.auth_public_key or settings.auth_public_key_file)
    path = key_file if key_file is not None else auth_dir(settings) / SIGNING_KEY_FILENAME
    if key_file is None and not path.is_file():
        if configured:
            _, source = configured_public_keys(settings)  # configured keys: read, nothing generated
            raise TokenFormatError(
                f"no signing key: --key not given and {path} does not exist; a key not among the server's public"
                f" keys ({source}) would be refused anyway: pass --key FILE"
            )
        raise TokenFormatError(
            f"no signing key at {path} (made by the first start of a server on --store {settings.store}, or by"
            " nmp-server keygen): pass the server's --store, --key FILE, or (quarantine --server) --token ADMIN_TOKEN"
        )
    try:
        pem = path.read_bytes()
    except OSError as exc:
        raise TokenFormatError(f"cannot read the signing key {path}: {exc.strerror or exc}") from None
    kid = key_id(load_private_key(pem).public_key())
    if configured:
        keys, source = configured_public_keys(settings)
        if kid not in keys:
            raise TokenFormatError(f"this signing key (kid {kid}) is not among the server's public keys ({source})")
    return pem


def cmd_keygen(args: argparse.Namespace) -> int:
    private, public = generate_key_pair()
    path = args.out / SIGNING_KEY_FILENAME
    if not write_private_key(path, private, exclusive=not args.force):
        print(f"nmp-server: {path} exists (pass --force to replace it)", file=sys.stderr)
        return 2
    write_public_key(args.out / PUBLIC_KEY_FILENAME, public)
    print(f"wrote {path} (private: keep it with the operators) and {args.out / PUBLIC_KEY_FILENAME}")
    print(
        f"key id {key_id(load_private_key(private).public_key())}; serve with"
        f" NMP_SERVER_AUTH_PUBLIC_KEY_FILE={args.out / PUBLIC_KEY_FILENAME} and sign with token issue --key {path}"
    )
    return 0


def cmd_token_issue(args: argparse.Namespace) -> int:
    settings = _settings(args)
    issued = mint_token(
        _signing_key(settings, args.key),
        subject=args.subject,
        scopes=args.scope,
        ttl_s=parse_duration(args.ttl),
        audience=args.audience or settings.auth_audience,
    )
    if args.json:
        doc = {
            "token": issued.token,
            "jti": issued.jti,
            "subject": issued.subject,
            "scopes": list(issued.scopes),
            "expires_at": issued.expires_at,
        }
        print(json.dumps(doc))
    else:
        print(issued.token)
        expires = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(issued.expires_at))
        print(
            f"jti {issued.jti}, subject {issued.subject}, scope {' '.join(issued.scopes)}, expires {expires}",
            file=sys.stderr,
        )
    return 0


def _revocation_target(args: argparse.Namespace) -> tuple[str, str, float | None]:
    """``("jti", id, exp)`` or ``("subject", name, None)`` from TARGET and the --jti/--subject flags."""
    target = args.target.strip()
    if args.subject:
        return "subject", check_subject(target), None
    if target.count(".") == 2 and not args.jti:
        try:
            claims = jwt.decode(target, options={"verify_signature": False})
        except jwt.InvalidTokenError as exc:
            raise TokenFormatError(f"TARGET looks like a token but cannot be read: {exc}") from None
        if not isinstance(claims.get("jti"), str):
            raise TokenFormatError("that token carries no jti")
        exp = claims.get("exp")
        return "jti", claims["jti"], float(exp) if isinstance(exp, int | float) else None
    if args.jti or _JTI.match(target):
        return "jti", target, None
    return "subject", check_subject(target), None


def cmd_token_revoke(args: argparse.Namespace) -> int:
    settings = _settings(args)
    kind, value, exp = _revocation_target(args)
    revocations = RevocationList(revocations_path(settings))
    if kind == "jti":
        revocations.revoke_token(value, expires_at=exp, reason=args.reason)
        print(f"revoked token {value} in {revocations.path}")
    else:
        entry = revocations.revoke_subject(value, reason=args.reason)
        print(f"revoked every token of {value!r} issued until {entry.before:.3f} in {revocations.path}")
    print("replicas reading this file refuse it within a second", file=sys.stderr)
    return 0


def cmd_token_revoked(args: argparse.Namespace) -> int:
    print(RevocationList(revocations_path(_settings(args))).snapshot().model_dump_json(indent=2))
    return 0


def cmd_quarantine(args: argparse.Namespace) -> int:
    settings = _settings(args)
    check_subject(args.subject)
    operator = args.operator or getpass.getuser()
    request = QuarantineRequest(
        subject=args.subject, maps=args.maps, dry_run=args.dry_run, revoke=not args.no_revoke, reason=args.reason
    )
    if args.server:
        report = _quarantine_remote(args, settings, operator, request)
    else:
        report = _quarantine_local(settings, operator, request)
    _print_summary(report)
    text = report.model_dump_json(indent=2)
    if args.out:
        args.out.write_text(text)
        print(f"wrote {args.out}", file=sys.stderr)
    else:
        print(text)
    return 0


def _quarantine_remote(
    args: argparse.Namespace, settings: ServerSettings, operator: str, request: QuarantineRequest
) -> QuarantineReport:
    token = args.token
    if token is None:
        pem = _signing_key(settings, args.key)
        token = mint_token(pem, subject=operator, scopes="admin", ttl_s=600, audience=settings.auth_audience).token
    r = httpx.post(
        args.server.rstrip("/") + QUARANTINE_PATH,
        content=request.model_dump_json(),
        headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"},
        timeout=600.0,
    )
    if r.status_code != 200:
        raise _Failed(f"the server answered {r.status_code}: {r.text[:500]}")
    return QuarantineReport.model_validate_json(r.content)


def _quarantine_local(settings: ServerSettings, operator: str, request: QuarantineRequest) -> QuarantineReport:
    from nmp.server import quarantine
    from nmp.server.storage import open_store

    if settings.backend == "memory":
        raise _Failed("a memory store lives inside its server: pass --server URL")
    revocations = RevocationList(revocations_path(settings)) if settings.auth else None
    reason = request.reason or f"quarantined by {operator}"
    with open_store(settings) as store:  # refused (flock) while a server holds it
        if revocations is not None and getattr(store, "revocation_backend", lambda: None)() is not None:
            revocations = SharedRevocationList(store.revocation_backend(), file=revocations)  # S3: every replica's
            revocations.close()  # no polling needed here
        return quarantine.run_quarantine(
            store,
            request.subject,
            writer=operator_name(operator),
            maps=request.maps,
            dry_run=request.dry_run,
            revoke=(lambda: revocations.revoke_subject(request.subject, reason=reason))
            if revocations is not None and request.revoke
            else None,
        )


def _print_summary(report: QuarantineReport) -> None:
    def say(text: str) -> None:
        print(text, file=sys.stderr)

    if report.revoked is not None:
        say(f"revoked every token of {report.subject!r} issued until {report.revoked.before:.3f}")
    for m in report.maps:
        counts: dict[str, int] = {}
        for t in m.tiles:
            counts[t.action] = counts.get(t.action, 0) + 1
        shown = ", ".join(f"{n} {a}" for a, n in sorted(counts.items())) or "nothing to do"
        say(f"map {m.map_id}: {len(m.commits)} commits by {report.subject} on {len(m.tiles)} tiles: {shown}")
        for t in m.tiles:
            if t.action != "restored" or t.built_upon:
                say(
                    f"  tile ({t.tx}, {t.ty}) {t.action}: {t.detail}"
                    + (f" [built on by {', '.join(t.built_by)}]" if t.built_by else "")
                )


class _Failed(Exception):
    pass


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (TokenFormatError, _Failed, NmpServerError, OSError, httpx.HTTPError) as exc:
        print(f"nmp-server {args.command}: {exc}", file=sys.stderr)
        return 2


# -- the serving options of authentication (server/cli.py adds them to its parser) -----------------

COMMANDS_EPILOG = (
    "operator commands: nmp-server keygen --out DIR | nmp-server token issue --subject vehicle-07 --scope write"
    " [--ttl 30d] | nmp-server token revoke JTI-OR-SUBJECT | nmp-server token revoked | nmp-server quarantine"
    " --subject vehicle-07 [--server URL] [--dry-run]; see nmp-server COMMAND --help"
)
_AUTH_OPTIONS: dict[str, type] = {
    "auth_public_key_file": Path,
    "auth_dir": Path,
    "auth_revocations_file": Path,
    "history_versions": int,
    "rate_limit_writes_per_s": float,
    "rate_limit_burst": int,
}


def add_auth_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group(
        "authentication",
        "bearer tokens (docs/api.md#authentication); with no key configured, a key pair is"
        " generated in <store>/_nmp_auth and tokens are required",
    )
    group.add_argument(
        "--no-auth",
        dest="auth",
        action="store_false",
        default=None,
        help="LOCAL DEVELOPMENT ONLY: no tokens, anyone who reaches the port may write",
    )
    group.add_argument("--auth-reads", choices=["token", "open"], help="reads need a token (default) or are open")
    for name, kind in _AUTH_OPTIONS.items():
        field = ServerSettings.model_fields[name]
        shown = "" if field.default is None else f"; default {field.default}"
        group.add_argument("--" + name.replace("_", "-"), type=kind, help=f"{field.description}{shown}")
    group.add_argument(
        "--cors-origin",
        dest="cors_origins",
        action="append",
        help="a web origin allowed to call the API (repeatable); default none: CORS off",
    )


def auth_arguments(args: argparse.Namespace) -> dict:
    """The settings the options of :func:`add_auth_arguments` gave (None: not given)."""
    return {name: getattr(args, name) for name in ("auth", "auth_reads", "cors_origins", *_AUTH_OPTIONS)}
