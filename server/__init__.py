"""The NMP tile server: versioned tiles of the global neural map prior over HTTP (docs/api.md).

``create_app`` builds the FastAPI app; ``nmp-server`` / ``python -m nmp.server`` runs it under uvicorn.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("neural-map-prior")
except PackageNotFoundError:  # pragma: no cover - running from a bare checkout
    __version__ = "0+unknown"
