"""Client errors.

ClientError
├── ServerUnavailable   – no answer, a connection error or a 5xx: retry later, keep working offline
├── RequestRejected     – a 4xx that retrying will not fix (bad payload, unknown map, ...)
│   └── MapConfigMismatch – the server's map layer has another grid or model than this one
└── ReplayError         – a scene or option the replay cannot run with
    └── PathError       – a folder the client cannot use (a file, not writable, cannot be created)
"""

from __future__ import annotations


class ClientError(Exception):
    """Base of every error the client raises on purpose."""


class ServerUnavailable(ClientError):
    """The tile service did not answer usefully (connection refused, timeout, 5xx)."""


class RequestRejected(ClientError):
    """The service refused a request for a reason that a retry will not change."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status
        self.detail = detail


class MapConfigMismatch(RequestRejected):
    """The map exists with a different resolution, tile size, channel count or model."""


class ReplayError(ClientError):
    """The replay cannot start (bad scene, bad options)."""


class PathError(ReplayError):
    """A folder given on the command line (store, cache, output) that cannot be used."""
