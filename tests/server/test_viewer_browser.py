"""The web map in a real browser: Debian's chromium, headless, over a live nmp-server with a few committed tiles.

The operator types the token into the page's form; the page must then draw every layer without a console
error, with a legend, and show a clicked tile's commit history.  Under CI=true a missing chromium fails the
test (CI installs it: make test-packages); elsewhere it skips.  ``NMP_VIEWER_SCREENSHOT=FILE`` saves the last
screenshot (the README's picture was taken the same way, of `make demo`'s store and its export-map).
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from nmp.contract.api import MapConfig
from nmp.contract.palette import CLASS_RGB
from nmp.server.routes.viewer import DEFAULT_ASSETS
from tests.support.browser import Chromium, chromium_path, running_under_ci
from tests.support.live import LiveServer

pytestmark = pytest.mark.e2e

MAP = "viewer-map"
OTHER_MAP = "another-map"
CONFIG = MapConfig(resolution_m=0.6, tile_cells=16, channels=4)  # 9.6 m tiles
TILE_M = 9.6
# (tx, ty) → the writers of its commits, oldest first
WRITES = {
    (0, 0): ["car-1", "car-1", "car-2"],
    (1, 0): ["car-1"],
    (-1, 1): ["car-3"],
    (5, 1): ["car-1", "car-1", "car-1", "car-1", "car-1"],
}
EMPTY_TILE = (2, 2)  # inside the view, never written
# The export: 0.15 m per pixel at zoom 2, so a 256 px PNG tile is 38.4 m; (z=2, x=1, y=-1) covers
# x in [38.4, 76.8) and y in [0, 38.4) m; a divider-coloured band across its rows 100–140 (y 17.4 … 23.4 m).
EXPORT_PNG = (2, 1, -1)
BAND_M = (45.0, 20.4)
MAP_BACKGROUND = (25, 25, 25)  # #191919, viewer.css


@pytest.fixture(scope="module")
def browser() -> Iterator[Chromium]:
    if chromium_path() is None:
        if running_under_ci():
            pytest.fail("chromium is not installed: make test-packages installs it (apt-get install -y chromium)")
        pytest.skip("chromium is not installed (apt-get install -y chromium)")
    if not (DEFAULT_ASSETS / "leaflet.js").is_file():
        if running_under_ci():
            pytest.fail("Leaflet is not fetched: make viewer-assets")
        pytest.skip("Leaflet is not fetched: make viewer-assets")
    with Chromium() as b:
        yield b


def write_export(folder: Path) -> Path:
    z, x, y = EXPORT_PNG
    rgba = np.zeros((256, 256, 4), dtype=np.uint8)
    rgba[100:140, :, :3] = CLASS_RGB["divider"]
    rgba[100:140, :, 3] = 255
    png = folder / "tiles" / str(z) / str(x) / f"{y}.png"
    png.parent.mkdir(parents=True)
    Image.fromarray(rgba, mode="RGBA").save(png)
    meta = {
        "tilejson": "3.0.0",
        "name": MAP,
        "tiles": ["{z}/{x}/{y}.png"],
        "tile_size": 256,
        "minzoom": 0,
        "maxzoom": 2,
        "metres_per_pixel_at_maxzoom": 0.15,
        "bounds_m": [-9.6, -9.6, 76.8, 38.4],
    }
    (folder / "tiles" / "tiles.json").write_text(json.dumps(meta))
    boundary = {"type": "LineString", "coordinates": [[-9.6, 0.5], [19.2, 0.5]]}
    feature = {"type": "Feature", "geometry": boundary, "properties": {"class": "boundary", "score": 0.9}}
    (folder / "map.geojson").write_text(
        json.dumps({"type": "FeatureCollection", "reference_frame": "map", "features": [feature]})
    )
    return folder


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    root = tmp_path_factory.mktemp("viewer")
    export = write_export(root / "export")
    live = LiveServer(root / "store", extra_args=("--viewer-export", str(export))).start()
    try:
        clients = {}
        for (tx, ty), writers in WRITES.items():
            etag = None
            for writer in writers:
                c = clients.setdefault(writer, live.client(subject=writer, scope="write"))
                if not etag:
                    c.put(f"/v1/maps/{MAP}", json=CONFIG.model_dump()).raise_for_status()
                tile = np.full(CONFIG.channels * CONFIG.tile_cells**2, 0.5, dtype="<f2").tobytes()
                condition = {"If-Match": etag} if etag else {"If-None-Match": "*"}
                r = c.put(f"/v1/maps/{MAP}/tiles/{tx}/{ty}", content=tile, headers=condition)
                r.raise_for_status()
                etag = r.headers["ETag"]
        other = clients["car-1"]  # a second map, which the export is not of
        other.put(f"/v1/maps/{OTHER_MAP}", json=CONFIG.model_dump()).raise_for_status()
        tile = np.zeros(CONFIG.channels * CONFIG.tile_cells**2, dtype="<f2").tobytes()
        other.put(f"/v1/maps/{OTHER_MAP}/tiles/0/0", content=tile, headers={"If-None-Match": "*"}).raise_for_status()
        for c in clients.values():
            c.close()
        yield live
    finally:
        live.stop()


def pixel(png: bytes, point: dict) -> tuple[int, int, int]:
    with Image.open(io.BytesIO(png)) as im:
        return im.convert("RGB").getpixel((point["x"], point["y"]))


def near(a: tuple[int, ...], b: tuple[int, ...], tol: int = 8) -> bool:
    return max(abs(int(p) - int(q)) for p, q in zip(a, b)) <= tol


def blended(hex_colour: str, alpha: float = 0.55) -> tuple[int, int, int]:
    """A rectangle's fill (viewer.js fillOpacity) over the map's background."""
    rgb = [int(hex_colour[i : i + 2], 16) for i in (1, 3, 5)]
    return tuple(round(alpha * c + (1 - alpha) * g) for c, g in zip(rgb, MAP_BACKGROUND))


def centre(browser: Chromium, tx: float, ty: float) -> dict:
    return browser.evaluate(f"nmpViewer.screenPoint({(tx + 0.5) * TILE_M}, {(ty + 0.5) * TILE_M})")


def choose_layer(browser: Chromium, title: str) -> None:
    browser.evaluate(
        "[...document.querySelectorAll('.leaflet-control-layers-base label')]"
        f".find(l => l.textContent.trim() === {json.dumps(title)}).querySelector('input').click()"
    )
    browser.pump(0.3)


def test_the_web_map_draws_its_layers_and_a_tiles_history(browser: Chromium, server: LiveServer, tmp_path) -> None:
    token = server.token("operator", scope="read")
    browser.navigate(server.url + "/viewer/")
    assert browser.evaluate("!document.getElementById('token-form').hidden")
    browser.evaluate("document.getElementById('token').focus()")
    browser.type_text(token)
    browser.evaluate("document.querySelector('#token-form button[type=submit]').click()")
    assert browser.wait_for("document.body.dataset.ready") == MAP
    browser.wait_for("document.body.dataset.raster === 'drawn' && nmpViewer.state.overlays.vectors !== undefined")
    browser.pump(0.6)  # the tiles fade in (Leaflet: 0.2 s)

    # coverage: non-blank where tiles exist, the map's background where none does
    shot = browser.screenshot()
    coverage = blended("#9e9ac8")
    for tx, ty in [(0, 0), (1, 0), (-1, 1)]:
        assert near(pixel(shot, centre(browser, tx, ty)), coverage), (tx, ty)
    assert near(pixel(shot, centre(browser, *EMPTY_TILE)), MAP_BACKGROUND, tol=6)
    band = browser.evaluate(f"nmpViewer.screenPoint({BAND_M[0]}, {BAND_M[1]})")
    assert near(pixel(shot, band), CLASS_RGB["divider"], tol=10)  # the export raster, in the palette's colour
    legend = browser.evaluate("document.getElementById('legend').innerText")
    assert legend.startswith("Coverage") and "stored tile (4)" in legend and "divider" in legend

    # commits per tile and last writer: each tile in its bucket's or writer's colour, with a legend
    choose_layer(browser, "Commits per tile")
    shot = browser.screenshot()
    assert near(pixel(shot, centre(browser, 0, 0)), blended("#cbc9e2"))  # 3 commits: "2–3"
    assert near(pixel(shot, centre(browser, -1, 1)), blended("#f2f0f7"))  # 1
    assert "16 or more" in browser.evaluate("document.getElementById('legend').innerText")
    choose_layer(browser, "Last writer")
    shot = browser.screenshot()
    legend = browser.evaluate("document.getElementById('legend').innerText")
    assert legend.splitlines()[1:4] == ["car-1", "car-2", "car-3"]  # by tiles last written: 2, 1, 1
    assert near(pixel(shot, centre(browser, 1, 0)), blended("#cc6677"))  # car-1
    assert near(pixel(shot, centre(browser, 0, 0)), blended("#332288"))  # car-2
    choose_layer(browser, "Freshness (age of the head)")
    shot = browser.screenshot()
    assert near(pixel(shot, centre(browser, 0, 0)), blended("#7a0177"))  # written a moment ago: "< 1 hour"

    # a click on a tile: its commit history from the commits endpoint, newest last
    p = centre(browser, 0, 0)
    for kind in ("mousePressed", "mouseReleased"):
        browser.send("Input.dispatchMouseEvent", type=kind, x=p["x"], y=p["y"], button="left", clickCount=1)
    browser.wait_for("document.querySelectorAll('#tile-commits tbody tr').length === 3")
    writers = browser.evaluate(
        "[...document.querySelectorAll('#tile-commits tbody tr')].map(r => r.cells[2].textContent)"
    )
    assert writers == WRITES[(0, 0)]
    assert "sha256" in browser.evaluate("document.getElementById('tile-facts').innerText")
    choose_layer(browser, "Coverage")
    shot = browser.screenshot()
    (tmp_path / "viewer.png").write_bytes(shot)
    if target := os.environ.get("NMP_VIEWER_SCREENSHOT"):
        Path(target).write_bytes(shot)

    # another map: its tiles, without the export's layers (the export is of viewer-map)
    browser.evaluate(
        f"(s => {{ s.value = {json.dumps(OTHER_MAP)}; s.dispatchEvent(new Event('change')); }})"
        "(document.getElementById('map-select'))"
    )
    assert browser.wait_for(f"document.body.dataset.ready === {json.dumps(OTHER_MAP)}")
    assert "stored tile (1)" in browser.evaluate("document.getElementById('legend').innerText")
    assert "decoded map" not in browser.evaluate("document.querySelector('.leaflet-control-layers').innerText")
    assert "Decoded map" not in browser.evaluate("document.getElementById('legend').innerText")

    # no console errors; only this origin; the token in headers only, never in a URL
    assert browser.console_errors() == []
    assert browser.requests and all(r["url"].startswith((server.url + "/", "data:", "blob:")) for r in browser.requests)
    assert not [r["url"] for r in browser.requests if token in r["url"]]
    api = [r for r in browser.requests if "/v1/" in r["url"] or "/viewer/export/" in r["url"]]
    assert api and all(r["headers"].get("Authorization") == f"Bearer {token}" for r in api)
    assert token not in browser.evaluate("location.href")
    assert browser.evaluate("sessionStorage.getItem('nmp-viewer-token')") == token
    assert browser.evaluate("localStorage.length") == 0
