from __future__ import annotations

from collections.abc import Iterator

import pytest

from nmp.server.storage import MemoryTileStore
from tests.support.store_suite import TileStoreSuite


class TestMemoryTileStore(TileStoreSuite):
    @pytest.fixture
    def store(self) -> Iterator[MemoryTileStore]:
        with MemoryTileStore() as store:
            yield store

    def test_not_durable(self, store: MemoryTileStore) -> None:
        assert store.durable is False
