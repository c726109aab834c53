"""Bodies the front wrote to disk (server/front_body.py): trusted only from the front, only from its folder."""

from __future__ import annotations

import os
from collections.abc import AsyncIterator
from pathlib import Path

import httpx
import pytest

from nmp.contract.api import TILE_MEDIA_TYPE, tile_path
from nmp.contract.geometry import TileKey
from nmp.server import front_body
from nmp.server.app import create_app
from nmp.server.settings import ServerSettings
from nmp.server.storage import MemoryTileStore
from tests.support.store_suite import CONFIG, MAP, tile_bytes

KEY = TileKey(1, 2)
SECRET = "s3cret-of-the-front"
CREATE = {"Content-Type": TILE_MEDIA_TYPE, "If-None-Match": "*"}


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    (tmp_path / "body").mkdir()
    return tmp_path / "body"


@pytest.fixture
def store() -> MemoryTileStore:
    s = MemoryTileStore()
    s.create_map(MAP, CONFIG)
    return s


@pytest.fixture
async def app_client(store: MemoryTileStore, folder: Path) -> AsyncIterator[httpx.AsyncClient]:
    settings = ServerSettings(backend="memory", auth=False, front_secret=SECRET, front_body_dir=folder)
    transport = httpx.ASGITransport(app=create_app(settings, store=store))
    async with httpx.AsyncClient(transport=transport, base_url="http://nmp.test") as client:
        yield client


def _from_front(path: Path | str, secret: str = SECRET) -> dict[str, str]:
    return {**CREATE, "X-NMP-Body-File": str(path), "X-NMP-Front-Secret": secret}


async def test_the_front_s_file_is_the_body(app_client: httpx.AsyncClient, store, folder: Path) -> None:
    (folder / "0000000001").write_bytes(tile_bytes(3))
    r = await app_client.put(tile_path(MAP, KEY), headers=_from_front(folder / "0000000001"))
    assert r.status_code == 201, r.text
    assert store.get(MAP, KEY).data == tile_bytes(3)


async def test_a_file_named_without_the_secret_is_refused_unread(
    app_client: httpx.AsyncClient, store, folder: Path
) -> None:
    (folder / "0000000002").write_bytes(tile_bytes(4))
    for headers in (
        _from_front(folder / "0000000002", secret="guessed"),
        {**CREATE, "X-NMP-Body-File": str(folder / "0000000002")},
        {**CREATE, "X-NMP-Front-Secret": "guessed"},
    ):
        r = await app_client.put(tile_path(MAP, KEY), headers=headers, content=tile_bytes(5))
        assert r.status_code == 400 and r.json()["error"] == "invalid_request", r.text
    assert store.get(MAP, KEY) is None  # nothing written, neither the file nor the sent body


async def test_only_a_regular_file_directly_in_the_folder_is_read(
    app_client: httpx.AsyncClient, store, folder: Path, tmp_path: Path
) -> None:
    outside = tmp_path / "0000000003"
    outside.write_bytes(tile_bytes(6))
    (folder / "0000000004").symlink_to(outside)
    (folder / "0000000005").mkdir()
    (folder / "sub").mkdir()
    (folder / "sub" / "0000000006").write_bytes(tile_bytes(6))
    for named in (
        outside,
        f"{folder}/../0000000003",
        folder / "0000000004",  # a link out of the folder
        folder / "0000000005",  # not a file
        folder / "sub" / "0000000006",
        folder / "missing",
        "/etc/passwd",
    ):
        r = await app_client.put(tile_path(MAP, KEY), headers=_from_front(named))
        assert r.status_code == 400 and r.json()["error"] == "invalid_request", (named, r.text)
    assert store.get(MAP, KEY) is None


async def test_an_app_without_a_front_secret_trusts_no_body_file(store, folder: Path) -> None:
    (folder / "0000000007").write_bytes(tile_bytes(7))
    settings = ServerSettings(backend="memory", auth=False, front_body_dir=folder)  # no secret set
    transport = httpx.ASGITransport(app=create_app(settings, store=store))
    async with httpx.AsyncClient(transport=transport, base_url="http://nmp.test") as client:
        r = await client.put(tile_path(MAP, KEY), headers=_from_front(folder / "0000000007", secret=""))
    assert r.status_code == 400
    assert store.get(MAP, KEY) is None


async def test_limits_apply_to_the_file_as_to_a_sent_body(store, folder: Path, monkeypatch) -> None:
    """Refused by its size before the route reads it, and never held whole: read a megabyte at a time."""
    reads: list[int] = []
    real = front_body._read_at
    monkeypatch.setattr(front_body, "_read_at", lambda fd, at, n: reads.append(n) or real(fd, at, n))
    (folder / "0000000008").write_bytes(os.urandom(5 << 19))  # 2.5 MiB
    settings = ServerSettings(
        backend="memory", auth=False, front_secret=SECRET, front_body_dir=folder, max_body_bytes=1 << 20
    )
    transport = httpx.ASGITransport(app=create_app(settings, store=store))
    async with httpx.AsyncClient(transport=transport, base_url="http://nmp.test") as client:
        r = await client.put(tile_path(MAP, KEY), headers=_from_front(folder / "0000000008"))
    assert r.status_code == 413 and r.json()["error"] == "payload_too_large", r.text
    assert max(reads, default=0) <= 1 << 20  # only the guard's drain reads it, chunk by chunk
    assert store.get(MAP, KEY) is None
