"""The web map's routes (server/routes/viewer.py) through the ASGI app: the page, its assets, the export, the 503.

The page in a real browser: tests/server/test_viewer_browser.py.
"""

from __future__ import annotations

import json
import re
import tomllib
from collections.abc import AsyncIterator
from fnmatch import fnmatch
from pathlib import Path

import httpx
import pytest

from nmp.contract.palette import palette_json
from nmp.server.app import create_app
from nmp.server.auth import read_access
from nmp.server.routes import viewer
from nmp.server.routes.viewer import DEFAULT_ASSETS, PAGE_DIR, PAGE_POLICY
from nmp.server.settings import ServerSettings
from nmp.server.storage import MemoryTileStore
from tests.support.auth import auth_settings, bearer

REPO = Path(__file__).resolve().parents[2]
needs_leaflet = pytest.mark.skipif(
    not (DEFAULT_ASSETS / "leaflet.js").is_file(), reason="Leaflet not fetched: make viewer-assets"
)


def fake_leaflet(folder: Path) -> Path:
    """A stand-in for Leaflet's dist folder (the routes only serve its files)."""
    (folder / "images").mkdir(parents=True)
    (folder / "leaflet.js").write_text("window.L = {};\n")
    (folder / "leaflet.css").write_text(".leaflet-container {}\n")
    (folder / "images" / "layers.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    return folder


def write_export(folder: Path) -> Path:
    """The part of an ``nmp-client export-map`` folder the viewer serves (client/export.py's layout)."""
    tiles = folder / "tiles"
    (tiles / "3" / "-1").mkdir(parents=True)
    (tiles / "3" / "-1" / "-2.png").write_bytes(b"\x89PNG\r\n\x1a\nfake")
    (tiles / "tiles.json").write_text(json.dumps({"name": "test-map", "tiles": ["{z}/{x}/{y}.png"], "maxzoom": 3}))
    (folder / "map.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": []}))
    return folder


def app_client(tmp_path: Path, **settings: object) -> httpx.AsyncClient:
    config = ServerSettings(backend="memory", **auth_settings(tmp_path / "revoked.json"), **settings)
    app = create_app(config, store=MemoryTileStore())
    return httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://nmp.test")


@pytest.fixture
async def client(tmp_path: Path) -> AsyncIterator[httpx.AsyncClient]:
    async with app_client(
        tmp_path, viewer_assets=fake_leaflet(tmp_path / "leaflet"), viewer_export=write_export(tmp_path / "export")
    ) as c:
        yield c


async def test_the_page_and_its_files_are_served_without_a_token(client: httpx.AsyncClient) -> None:
    r = await client.get("/viewer", follow_redirects=False)
    assert r.status_code == 308 and r.headers["location"] == "/viewer/"
    page = await client.get("/viewer/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert page.headers["content-security-policy"] == PAGE_POLICY
    assert "connect-src 'self'" in PAGE_POLICY and "script-src 'self'" in PAGE_POLICY
    for src in re.findall(r'(?:src|href)="([^":]+)"', page.text):  # data: URLs aside
        r = await client.get("/viewer/" + src)
        assert r.status_code == 200, src
    assert (await client.get("/viewer/viewer.js")).headers["content-type"].startswith("text/javascript")
    assert (await client.get("/viewer/leaflet/images/layers.png")).status_code == 200
    assert (await client.get("/viewer/palette.json")).json() == palette_json()
    assert "--nmp-divider" in (await client.get("/viewer/palette.css")).text
    assert (await client.get("/viewer/config.json")).json() == {"export": True}


@pytest.mark.parametrize("name", ["../app.py", "leaflet/../../app.py", "leaflet/LICENSE", "index.htm", "%2e%2e/x"])
async def test_nothing_else_is_served(client: httpx.AsyncClient, name: str) -> None:
    r = await client.get("/viewer/" + name)
    assert r.status_code == 404


async def test_without_leaflet_the_page_answers_503_saying_how_to_install_it(tmp_path: Path) -> None:
    async with app_client(tmp_path, viewer_assets=tmp_path / "absent") as c:
        for path in ("/viewer/", "/viewer/leaflet/leaflet.js"):
            r = await c.get(path)
            assert r.status_code == 503, path
            assert r.json()["error"] == "viewer_not_installed"
            assert "make viewer-assets" in r.json()["detail"]
        assert (await c.get("/viewer/config.json")).json() == {"export": False}


async def test_the_export_needs_a_read_token_and_answers_204_where_nothing_was_decoded(
    client: httpx.AsyncClient,
) -> None:
    assert (await client.get("/viewer/export/tiles.json")).status_code == 401
    assert (await client.get("/viewer/export/tiles/3/-1/-2.png")).status_code == 401
    read = bearer("operator", "read")
    assert (await client.get("/viewer/export/tiles.json", headers=read)).json()["name"] == "test-map"
    png = await client.get("/viewer/export/tiles/3/-1/-2.png", headers=read)
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert (await client.get("/viewer/export/tiles/3/5/5.png", headers=read)).status_code == 204
    assert (await client.get("/viewer/export/tiles/3/../5.png", headers=read)).status_code == 404
    assert (await client.get("/viewer/export/tiles/3/a/5.png", headers=read)).status_code == 422
    geo = await client.get("/viewer/export/map.geojson", headers=read)
    assert geo.headers["content-type"] == "application/geo+json"
    # a map-frame export has no planar copy: the page draws map.geojson itself
    assert (await client.get("/viewer/export/map-frame.geojson", headers=read)).status_code == 404
    assert (await client.get("/viewer/export/map-frame.geojson")).status_code == 401


async def test_without_an_export_folder_its_routes_say_so(tmp_path: Path) -> None:
    async with app_client(tmp_path, viewer_assets=fake_leaflet(tmp_path / "leaflet")) as c:
        assert (await c.get("/viewer/config.json")).json() == {"export": False}
        r = await c.get("/viewer/export/tiles.json", headers=bearer("operator", "read"))
        assert r.status_code == 404 and "--viewer-export" in r.json()["detail"]


def test_the_exports_routes_need_read_access() -> None:
    """The decoded map is the fleet's product, as the tiles are: its files need what a tile read needs."""
    export = [r for r in viewer.router.routes if "/export/" in r.path]
    assert len(export) == 4
    for route in export:
        assert read_access in {d.call for d in route.dependant.dependencies}, route.path


def test_the_page_loads_nothing_from_elsewhere() -> None:
    """No CDN, no external URL: every http(s) address in the page's files is absent (Leaflet is local)."""
    for path in PAGE_DIR.glob("*.*"):
        text = path.read_text()
        assert not re.search(r"https?://", text), path.name
        assert not re.search(r"""(src|href)\s*=\s*["']//""", text), path.name


def test_the_token_never_goes_into_a_url() -> None:
    """The token travels in the Authorization header only; the form cannot submit it anywhere."""
    js = (PAGE_DIR / "viewer.js").read_text()
    html = (PAGE_DIR / "index.html").read_text()
    assert 'Authorization: "Bearer " + state.token' in js
    uses = [line for line in js.splitlines() if "token" in line.lower() and ("`" in line or "?" in line)]
    assert not [line for line in uses if re.search(r"[?&][^=]*=\$\{[^}]*token", line, re.I)], uses
    assert "location" not in js and "history.pushState" not in js and "localStorage" not in js
    token_input = re.search(r"<input[^>]*id=\"token\"[^>]*>", html).group(0)
    assert "name=" not in token_input  # an input without a name is never part of a form submission
    assert "form-action 'none'" in PAGE_POLICY


def test_the_viewer_ships_as_package_data() -> None:
    """``pip install '.[server]'`` carries the page, and Leaflet where make viewer-assets fetched it."""
    data = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["nmp.server"]
    server = REPO / "server"
    files = [p.relative_to(server).as_posix() for p in (server / "viewer").rglob("*") if p.is_file()]
    shipped = [f for f in files if not f.split("/")[-1].startswith(".")]
    assert shipped and all(any(fnmatch(f, pattern) for pattern in data) for f in shipped), shipped


@needs_leaflet
def test_make_fetched_leaflet_is_what_the_makefile_pins() -> None:
    text = (REPO / "Makefile").read_text()
    version = re.search(r"^LEAFLET_VERSION\s*:=\s*(\S+)", text, re.M).group(1)
    assert (DEFAULT_ASSETS / f".leaflet-{version}").is_file()
    assert f"Leaflet {version}" in (DEFAULT_ASSETS / "leaflet.js").read_text()[:200]
