"""Settings of the tile server deployable (environment prefix ``NMP_SERVER_``)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

MiB = 1 << 20


class ServerSettings(BaseSettings):
    """Everything the server needs to start; ``NMP_SERVER_STORE=/data/nmp`` etc. override the defaults."""

    model_config = SettingsConfigDict(env_prefix="NMP_SERVER_", extra="ignore")

    store: Path = Field(Path(".nmp/store"), description="store directory (the Zarr hierarchy and its metadata)")
    backend: Literal["zarr", "memory"] = Field("zarr", description="'memory' keeps nothing across restarts")
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535, description="0 picks a free port")
    max_body_bytes: int = Field(64 * MiB, gt=0, description="largest request body, after zstd decoding")
    max_batch_tiles: int = Field(256, ge=1, description="most tiles in one batch read or write")
    worker_threads: int = Field(
        64, ge=4, description="threads for blocking store calls; requests waiting on a busy tile's lock hold one each"
    )
    log_level: Literal["critical", "error", "warning", "info", "debug"] = "info"
    access_log: bool = Field(False, description="log every request (uvicorn access log)")


@lru_cache
def get_settings() -> ServerSettings:
    """The process-wide settings, read from the environment once."""
    return ServerSettings()
