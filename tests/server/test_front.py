"""The single-machine deployment (deploy/front.py): nginx sends version objects from disk, the app the rest."""

from __future__ import annotations

import shutil
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from nmp.contract.api import heads_path, map_path, tile_path
from nmp.contract.geometry import TileKey
from tests.support.store_suite import CONFIG, MAP, tile_bytes

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "deploy"))
from front import Front, nginx_binary  # noqa: E402

pytestmark = pytest.mark.skipif(
    shutil.which("nginx") is None and not Path("/usr/sbin/nginx").exists(), reason="needs nginx"
)
OCTETS = {"Content-Type": "application/octet-stream", "Accept-Encoding": "identity"}
KEY = TileKey(3, -1)


def _served_by_app(front: Front) -> float:
    text = httpx.get(front.app_url + "/metrics").text
    route = 'route="/v1/maps/{map_id}/tiles/{tx}/{ty}/versions/{version}"'
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines() if route in line and "_total{" in line)


@pytest.fixture
def front(tmp_path: Path) -> Iterator[Front]:
    assert nginx_binary()
    with Front(tmp_path / "store", workers=1, env={"NMP_SERVER_AUTH": "false"}) as f:
        yield f


def test_versions_come_from_disk_and_the_app_answers_the_rest(front: Front) -> None:
    with httpx.Client(base_url=front.url, headers=OCTETS) as http:
        assert http.put(
            map_path(MAP), json=CONFIG.model_dump(), headers={"Content-Type": "application/json"}
        ).is_success
        etag = http.put(tile_path(MAP, KEY), content=tile_bytes(1), headers={"If-None-Match": "*"}).headers["ETag"]
        r = http.get(tile_path(MAP, KEY))
        assert r.status_code == 307
        url = r.headers["Location"]
        first = http.get(url)  # the app answers once and leaves the decoded bytes for the front
        assert first.content == tile_bytes(1) and first.headers["ETag"] == etag
        before = _served_by_app(front)
        for _ in range(3):
            again = http.get(url)
            assert again.content == tile_bytes(1) and again.headers["ETag"] == etag
            assert again.headers["Cache-Control"] == "public, max-age=31536000, immutable"
        zstd = http.get(url + ".zst")
        assert zstd.headers["Content-Encoding"] == "zstd" and zstd.headers["ETag"] == etag[:-1] + '-zstd"'
        assert _served_by_app(front) == before  # nginx sent them from the store's disk
        followed = http.get(tile_path(MAP, KEY), follow_redirects=True)
        assert followed.content == tile_bytes(1)
        heads = http.get(heads_path(MAP), params={"bbox": "-100,-100,100,100"}).json()["tiles"]
        assert [(t["etag"], t["url"]) for t in heads] == [(etag, url)]
        v2 = http.put(tile_path(MAP, KEY), content=tile_bytes(2), headers={"If-Match": etag}).headers["ETag"]
        assert http.get(url).content == tile_bytes(1)  # the old version's URL still names the old bytes
        assert http.get(tile_path(MAP, KEY), follow_redirects=True).headers["ETag"] == v2


def test_the_front_asks_the_app_whether_a_token_may_read(tmp_path: Path) -> None:
    with Front(tmp_path / "store", workers=1, env={"NMP_SERVER_AUTH": "true"}) as front:
        url = tile_path(MAP, KEY) + "/versions/1-0123456789abcdef"
        r = httpx.get(front.url + url)
        assert r.status_code == 401 and r.json()["error"] == "unauthorized"
        assert "Bearer" in r.headers.get("WWW-Authenticate", "")
        bad = httpx.get(front.url + url, headers={"Authorization": "Bearer not-a-token"})
        assert bad.status_code == 401
