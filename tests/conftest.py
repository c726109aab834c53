"""Fixtures shared by every test folder."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.support import LiveServer

pytest_plugins = ["tests.scaleout_fixtures"]  # postgres_server, s3_server, database_url, bucket


@pytest.fixture
def live_server(tmp_path: Path) -> Iterator[LiveServer]:
    """A real ``python -m nmp.server`` (Zarr store in ``tmp_path / 'store'``) on 127.0.0.1, started.

    ``.url`` is the base URL; ``.kill()`` is a SIGKILL, ``.start()`` brings it back on the same store
    and port, ``.store`` is the store directory.  Stopped at teardown.
    """
    server = LiveServer(tmp_path / "store").start()
    try:
        yield server
    finally:
        server.stop()
