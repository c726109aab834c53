"""Fixtures for the scale-out tests: a real PostgreSQL and a real S3 (SeaweedFS) on 127.0.0.1.

One server of each per test session (started on first use, stopped at the end); each test gets a fresh
database (``database_url``) and a fresh bucket (``bucket``), dropped afterwards. A test may stop or kill
a session server to inject a fault: the per-test fixtures start it again at teardown, so the next test
finds it up, on the same port and data.

Without the binaries the fixtures skip with the install command, except under ``CI=true``, where they
fail: CI must never pass by skipping these tests. Mark tests that use them ``@pytest.mark.scaleout``.
"""

from __future__ import annotations

import itertools
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.support.services import PostgresServer, SeaweedS3, ServiceNotInstalled

_serial = itertools.count()


def _unavailable(exc: Exception) -> None:
    message = f"scale-out test servers unavailable: {exc}"
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(message, pytrace=False)
    pytest.skip(message)


def _ensure_running(server: PostgresServer | SeaweedS3) -> None:
    """Bring back a session server that a fault test stopped or killed (and did not restart)."""
    if not server.running:
        server.start()


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[PostgresServer]:
    """The session's PostgreSQL: ``.dsn``, ``.port``, ``create_database(name)``, ``stop()/kill()/start()``.

    Its data lives in a fresh ``tempfile.mkdtemp()`` (as root the server runs as ``postgres``, which cannot
    enter pytest's root-owned temp folders), removed at the end.
    """
    root = Path(tempfile.mkdtemp(prefix="nmp-test-postgres-"))
    server = PostgresServer(root)
    try:
        server.start()
    except ServiceNotInstalled as exc:
        shutil.rmtree(root, ignore_errors=True)
        _unavailable(exc)
    try:
        yield server
    finally:
        server.stop()
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="session")
def s3_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SeaweedS3]:
    """The session's S3 server: ``.endpoint_url``, ``.access_key``, ``.secret_key``, ``.region``,
    ``create_bucket(name)``, ``obstore_store(bucket)``, ``stop()/kill()/start()``. Data in pytest's temp dir."""
    server = SeaweedS3(tmp_path_factory.mktemp("seaweedfs"))
    try:
        server.start()
    except ServiceNotInstalled as exc:
        _unavailable(exc)
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture
def database_url(postgres_server: PostgresServer) -> Iterator[str]:
    """A DSN to a fresh, empty database of its own (``postgresql://postgres@127.0.0.1:PORT/test_N``)."""
    name = f"test_{os.getpid()}_{next(_serial)}"
    url = postgres_server.create_database(name)
    try:
        yield url
    finally:
        _ensure_running(postgres_server)
        postgres_server.drop_database(name)


@pytest.fixture
def bucket(s3_server: SeaweedS3) -> Iterator[str]:
    """The name of a fresh, empty bucket of its own on ``s3_server``; deleted with its objects afterwards."""
    name = s3_server.create_bucket(f"test-{os.getpid()}-{next(_serial)}")
    try:
        yield name
    finally:
        _ensure_running(s3_server)
        s3_server.delete_bucket(name)
