"""The single-machine deployment (deploy/front.py): nginx sends version objects from disk, the app the rest."""

from __future__ import annotations

import json
import re
import shutil
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from nmp.contract.api import MapConfig, heads_path, map_path, tile_path
from nmp.contract.geometry import TileKey
from tests.support.auth import TEST_PUBLIC_KEY, bearer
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


def _put_head(front: Front, key: TileKey, nbytes: int, headers: dict[str, str] | None = None) -> bytes:
    extra = "".join(f"{k}: {v}\r\n" for k, v in (headers or {}).items())
    return (
        f"PUT {tile_path(MAP, key)} HTTP/1.1\r\nHost: {front.host}\r\nContent-Type: application/octet-stream\r\n"
        f"If-None-Match: *\r\nContent-Length: {nbytes}\r\nConnection: close\r\n{extra}\r\n"
    ).encode()


def test_a_tile_put_reaches_the_app_as_a_file_the_front_wrote(front: Front) -> None:
    big = MapConfig(resolution_m=0.5, tile_cells=128, channels=32)  # 1 MiB tiles: past nginx's body buffer
    with httpx.Client(base_url=front.url, headers=OCTETS) as http:
        assert http.put(map_path(MAP), json=big.model_dump(), headers={"Content-Type": "application/json"}).is_success
    body = tile_bytes(5, big)
    half = len(body) // 2
    with socket.create_connection((front.host, front.port), timeout=10) as s:
        s.sendall(_put_head(front, KEY, len(body)) + body[:half])
        deadline = time.monotonic() + 5
        while not any((front.run / "body").iterdir()) and time.monotonic() < deadline:
            time.sleep(0.02)
        (held,) = (front.run / "body").iterdir()  # nginx holds the body, on disk, before the app sees the PUT
        assert 0 < held.stat().st_size <= half
        s.sendall(body[half:])
        answer = s.makefile("rb").read()
    assert answer.startswith(b"HTTP/1.1 201"), answer[:200]
    deadline = time.monotonic() + 5
    while any((front.run / "body").iterdir()) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not any((front.run / "body").iterdir())  # nginx removes it once the request ends
    with httpx.Client(base_url=front.url, headers=OCTETS, follow_redirects=True) as http:
        assert http.get(tile_path(MAP, KEY)).content == body
        chunked = http.put(  # no Content-Length: nginx still writes the file, the app still reads it whole
            tile_path(MAP, TileKey(0, 0)), content=iter([body[:1000], body[1000:]]), headers={"If-None-Match": "*"}
        )
        assert chunked.status_code == 201, chunked.text
        assert http.get(tile_path(MAP, TileKey(0, 0))).content == body


def test_the_app_trusts_a_body_file_only_from_its_front(front: Front) -> None:
    """A client that reaches the app, or sends the front's headers through it, cannot make it read a file."""
    victim = front.run / "body" / "0000000042"
    victim.write_bytes(tile_bytes(6))
    forged = {"X-NMP-Body-File": str(victim), "X-NMP-Front-Secret": "guessed", "If-None-Match": "*"}
    with httpx.Client(headers=OCTETS) as http:
        made = http.put(
            front.url + map_path(MAP), json=CONFIG.model_dump(), headers={"Content-Type": "application/json"}
        )
        assert made.is_success
        for url in (front.app_url, front.url):
            r = http.put(url + tile_path(MAP, KEY), content=b"", headers=forged)
            assert r.status_code in (400, 422), r.text
        # through the front the forged file name is replaced by nginx's own: the sent body is what is written
        r = http.put(
            front.url + tile_path(MAP, KEY), content=tile_bytes(7), headers={**forged, "X-NMP-Front-Secret": ""}
        )
        assert r.status_code == 201, r.text
        assert http.get(front.url + tile_path(MAP, KEY), follow_redirects=True).content == tile_bytes(7)


def _answer_to_partial_put(front: Front, key: TileKey, nbytes: int, headers: dict[str, str]) -> bytes:
    """Send a PUT's head and the first KiB of its body only: what the front answers without the rest."""
    with socket.create_connection((front.host, front.port), timeout=10) as s:
        s.sendall(_put_head(front, key, nbytes, headers) + b"\0" * 1024)
        answer = s.makefile("rb")
        head = b"".join(iter(answer.readline, b"\r\n"))  # not until the close: nginx lingers for the rest
        length = int(re.search(rb"Content-Length: (\d+)", head, re.IGNORECASE).group(1))
        return head + b"\r\n" + answer.read(length)


def test_the_front_stores_no_body_of_a_put_it_would_refuse(tmp_path: Path) -> None:
    """A PUT whose token may not write is answered before its body is read; one token holds at most
    ``put_bodies_per_token`` bodies on the front's disk at once (the rest: 503 server_busy)."""
    big = MapConfig(resolution_m=0.5, tile_cells=128, channels=32)
    body = tile_bytes(8, big)
    env = {
        "NMP_SERVER_AUTH": "true",
        "NMP_SERVER_AUTH_PUBLIC_KEY": TEST_PUBLIC_KEY.decode(),
        "NMP_SERVER_AUTH_REVOCATIONS_FILE": str(tmp_path / "revoked.json"),
    }
    with Front(tmp_path / "store", workers=1, env=env, put_bodies_per_token=2) as front:
        admin = {**bearer(), "Content-Type": "application/json"}
        assert httpx.put(front.url + map_path(MAP), json=big.model_dump(), headers=admin).is_success
        for headers, status, code in (
            ({}, 401, "unauthorized"),
            ({"Authorization": "Bearer not-a-token"}, 401, "unauthorized"),
            (bearer("reader", "read"), 403, "insufficient_scope"),
        ):
            answer = _answer_to_partial_put(front, KEY, len(body), headers)
            assert answer.startswith(f"HTTP/1.1 {status}".encode()), answer[:300]
            assert json.loads(answer.split(b"\r\n\r\n", 1)[1])["error"] == code, answer
        writer = bearer("vehicle-1", "write")
        held = []
        HELD = 300_000  # past nginx's 256 KiB body buffer: the body is in a file
        for i in range(2):  # two bodies of vehicle-1 on the front's disk, not yet complete
            s = socket.create_connection((front.host, front.port), timeout=10)
            s.sendall(_put_head(front, TileKey(i, 5), len(body), writer) + body[:HELD])
            held.append(s)
        deadline = time.monotonic() + 5
        while len(list((front.run / "body").iterdir())) < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        third = _answer_to_partial_put(front, TileKey(2, 5), len(body), writer)
        assert third.startswith(b"HTTP/1.1 503"), third[:300]
        assert json.loads(third.split(b"\r\n\r\n", 1)[1])["error"] == "server_busy"
        other = httpx.put(
            front.url + tile_path(MAP, TileKey(3, 5)),
            content=body,
            headers={**bearer("vehicle-2", "write"), **OCTETS, "If-None-Match": "*"},
        )
        assert other.status_code == 201, other.text  # another token is not held up
        for s in held:
            s.sendall(body[HELD:])
            assert s.makefile("rb").read().startswith(b"HTTP/1.1 201")
            s.close()
