"""Administration (``admin`` scope): the revocation list and quarantining a writer, ``/v1/admin``."""

from __future__ import annotations

from fastapi import APIRouter
from starlette.concurrency import run_in_threadpool

from nmp.contract.api import ADMIN_PREFIX, ErrorBody, QuarantineReport, QuarantineRequest, Revocations, RevokeRequest
from nmp.server import quarantine
from nmp.server.auth import AdminAccess, Authenticator, AuthenticatorDep, operator_name
from nmp.server.deps import StoreDep, WriterDep
from nmp.server.errors import InvalidRequest

router = APIRouter(
    prefix=ADMIN_PREFIX,
    tags=["admin"],
    dependencies=[AdminAccess],
    responses={code: {"model": ErrorBody} for code in (400, 401, 403, 404, 415)},
)


def _revocations(auth: Authenticator):
    if auth.revocations is None:
        raise InvalidRequest("authentication is off (NMP_SERVER_AUTH=false): there are no tokens to revoke")
    return auth.revocations


@router.get("/revocations")
async def list_revocations(auth: AuthenticatorDep) -> Revocations:
    return await run_in_threadpool(_revocations(auth).snapshot)


@router.post("/revocations")
async def revoke(request: RevokeRequest, auth: AuthenticatorDep) -> Revocations:
    """Revoke one token (``jti``) or every token issued so far to a ``subject``; every replica follows within ~1 s."""
    revocations = _revocations(auth)
    if (request.jti is None) == (request.subject is None):
        raise InvalidRequest("give exactly one of jti and subject")
    if request.jti is not None:
        await run_in_threadpool(
            lambda: revocations.revoke_token(request.jti, expires_at=request.expires_at, reason=request.reason)
        )
    else:
        await run_in_threadpool(lambda: revocations.revoke_subject(request.subject, reason=request.reason))
    return await run_in_threadpool(revocations.snapshot)


@router.post("/quarantine")
async def quarantine_writer(
    request: QuarantineRequest, store: StoreDep, auth: AuthenticatorDep, operator: WriterDep
) -> QuarantineReport:
    """Revoke a writer's tokens, then restore every tile whose latest commits are its to the version before them.

    Tiles that other writers built on are reported, not changed (server/quarantine.py).
    """
    revoke = None
    if request.revoke and auth.revocations is not None:
        revocations = auth.revocations
        reason = request.reason or f"quarantined by {operator}"
        revoke = lambda: revocations.revoke_subject(request.subject, reason=reason)  # noqa: E731
    return await run_in_threadpool(
        lambda: quarantine.run_quarantine(
            store,
            request.subject,
            writer=operator_name(operator),
            maps=request.maps,
            dry_run=request.dry_run,
            revoke=revoke,
        )
    )
