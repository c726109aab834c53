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


# Made first when the suite runs on several workers (`make test`: pytest-xdist, one file per worker at a time): the
# tiny pipeline's module fixture (~100 s) and its tests are the longest file, the end of the run's critical path.
_LONGEST_FILES = ("tests/training/test_end_to_end.py",)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        # schemathesis gives every operation's test (tests/server/test_fuzz.py) the function's node id; pytest-xdist,
        # which schedules by node id, would run one operation of 22. Each gets its own: `…::test[GET /healthz]`.
        if item.name.endswith("]") and not item.nodeid.endswith("]"):
            own = f"{item.parent.nodeid}::{item.name}"
            if hasattr(item, "_id"):  # pytest >= 9.2 keeps a structured node id
                item._id = type(item._id).parse(own)
            else:
                item._nodeid = own
    if hasattr(config, "workerinput"):  # an xdist worker: every worker sorts alike, so they agree on the order
        items.sort(key=lambda item: item.nodeid.split("::")[0] not in _LONGEST_FILES)
