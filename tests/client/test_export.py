"""``export-map``: a map layer decoded tile by tile into Zarr, z/x/y PNG tiles and GeoJSON, read back by GIS tools.

The prior tiles are painted by hand and the decoder is a stand-in whose output is known (a 3 × 3 mean of the
first three channels, upsampled): the export must equal that decoder run on the whole map at once (no seams),
and its files must open in xarray, pyogrio/shapely and PIL.
"""

from __future__ import annotations

import json

import numpy as np
import pyogrio
import pytest
import shapely
import torch
import torch.nn.functional as F
import xarray as xr
from PIL import Image

from nmp.client.export import ExportError, ExportOptions, export_map, load_probabilities
from nmp.client.tiles import TileClient, TileWrite
from nmp.contract.geometry import TileKey
from nmp.contract.palette import CLASS_RGB
from nmp.maps.world import GeoReference
from tests.client.conftest import TINY_GRID
from tests.support.auth import token

R = TINY_GRID.resolution_m  # 0.3 m prior cells, 64 to a 19.2 m tile; the tiny model decodes at 0.15 m (× 2)
T = TINY_GRID.tile_cells
DIVIDER_Y, BOUNDARY_Y, OBSERVED_Y = 5.0, 12.0, 15.0
CROSSING = (5.0, 2.0, 9.0, 8.0)  # x0, y0, x1, y1 in tile (0, 0)


def _decode(features: torch.Tensor) -> torch.Tensor:
    """The stand-in decoder: a 3 × 3 mean (so a tile's border needs its neighbour's cells), then × 2 upsampling."""
    x = F.avg_pool2d(features[:, :3], 3, stride=1, padding=1, count_include_pad=True)
    return ((x - 0.5) * 20).repeat_interleave(2, dim=2).repeat_interleave(2, dim=3)


def _painted(key: TileKey) -> np.ndarray:
    """Prior tile ``key`` with a divider along y = 5 m, a boundary at y = 12 m, a crossing in tile (0, 0)."""
    j, i = np.meshgrid(np.arange(T), np.arange(T))
    x, y = (key.tx * T + j + 0.5) * R, (key.ty * T + i + 0.5) * R
    tile = np.zeros(TINY_GRID.tile_shape, dtype=np.float32)
    tile[7][y < OBSERVED_Y] = 0.1  # observed cells; above 15 m the prior stays empty
    tile[0][np.abs(y - DIVIDER_Y) < 0.4] = 1.0
    tile[2][np.abs(y - BOUNDARY_Y) < 0.4] = 1.0
    x0, y0, x1, y1 = CROSSING
    tile[1][(x > x0) & (x < x1) & (y > y0) & (y < y1)] = 1.0
    return tile.astype(np.float16)


@pytest.fixture
def decoder(tiny_model, monkeypatch):
    monkeypatch.setattr(tiny_model.net, "decode", _decode)
    return tiny_model


async def _layer(service, model) -> TileClient:
    _, http = await service()
    client = TileClient(http, "city", TINY_GRID, writer="v", model_id=model.model_id, token=token("v", "write"))
    await client.ensure_map()
    return client


async def _write(client: TileClient, key: TileKey, tile: np.ndarray) -> None:
    head = (await client.read([key]))[key].etag
    result = await client.write([TileWrite(key, tile, base_etag=head)])
    assert result[key].status in (200, 201)


async def test_export_writes_seamless_zarr_png_and_geojson(tmp_path, service, decoder) -> None:
    client = await _layer(service, decoder)
    for key in (TileKey(0, 0), TileKey(1, 0)):
        await _write(client, key, _painted(key))
    out = tmp_path / "export"
    report = await export_map(client, decoder, ExportOptions(out=out, png_levels=2))
    assert (report.tiles, report.decoded, report.changed) == (2, 2, 2)

    # Seams: the two tiles as exported equal the stand-in decoder run on both at once.
    both = np.concatenate([_painted(TileKey(0, 0)), _painted(TileKey(1, 0))], axis=2).astype(np.float32)
    whole = torch.sigmoid(_decode(torch.from_numpy(both)[None]))[0].numpy()
    exported = np.concatenate([load_probabilities(out, TileKey(0, 0)), load_probabilities(out, TileKey(1, 0))], axis=2)
    seen = ~np.isnan(exported)
    assert np.allclose(exported[seen], whole[seen], atol=2e-3)
    assert seen[:, : int(OBSERVED_Y / R * 2) - 1].all() and not seen[:, int(OBSERVED_Y / R * 2) + 1 :].any()

    # Zarr: xarray reads the probabilities with their coordinates (cell centres, metres).
    ds = xr.open_zarr(out / "map.zarr")
    p = ds["probability"]
    assert p.dims == ("class", "y", "x") and p.shape == (3, 2 * T, 4 * T)
    assert ds.x.values[0] == pytest.approx(0.075) and ds.y.values[-1] == pytest.approx(T * R - 0.075)
    assert float(p.sel(x=30.0, y=DIVIDER_Y, method="nearest")[0]) > 0.9  # the divider in tile (1, 0)
    assert float(p.sel(x=30.0, y=8.0, method="nearest")[0]) < 0.1
    assert np.isnan(float(p.sel(x=30.0, y=17.0, method="nearest")[0]))  # never observed
    assert ds.attrs["classes"] == ["divider", "crossing", "boundary"] and ds.attrs["model"] == decoder.model_id

    # PNG tiles: one pixel per decoded cell at the top zoom, north up, empty cells transparent.
    tilejson = json.loads((out / "tiles" / "tiles.json").read_text())
    assert tilejson["maxzoom"] == 2 and tilejson["metres_per_pixel_at_maxzoom"] == pytest.approx(R / 2)
    native = sorted((out / "tiles" / "2").rglob("*.png"))
    assert {(int(p.parent.name), int(p.stem)) for p in native} == {(0, -1)}  # 38.4 m a side: both prior tiles
    img = np.asarray(Image.open(out / "tiles" / "2" / "0" / "-1.png").convert("RGBA"))
    row = 256 - 1 - int(DIVIDER_Y / (R / 2))  # y = 5 m, counted from the tile's bottom (y = 0)
    assert (img[row - 1 : row + 2, 100, :3] == CLASS_RGB["divider"]).all(axis=-1).any()
    assert img[0, :, 3].max() == 0 and img[-1, :, 3].min() == 255  # y = 38 m never observed, y = 0 m observed
    assert (out / "tiles" / "0" / "0" / "-1.png").is_file() and (out / "legend.png").is_file()

    # GeoJSON: pyogrio (GDAL) reads it; the divider crosses the tile seam at x = 19.2 m in one piece.
    meta, _, wkb, fields = pyogrio.raw.read(out / "map.geojson")
    geoms = shapely.from_wkb(wkb)
    classes = fields[list(meta["fields"]).index("class")]
    dividers = [g for g, c in zip(geoms, classes) if c == "divider"]
    assert len(dividers) == 1 and dividers[0].geom_type == "LineString"
    x0, y0, x1, y1 = dividers[0].bounds
    assert x0 < 2.0 and x1 > 36.0 and abs(y0 - DIVIDER_Y) < 0.3 and abs(y1 - DIVIDER_Y) < 0.3
    crossings = [g for g, c in zip(geoms, classes) if c == "crossing"]
    assert len(crossings) == 1 and crossings[0].geom_type == "Polygon"
    assert crossings[0].area == pytest.approx(4 * 6, rel=0.25)
    assert json.loads((out / "map.geojson").read_text())["reference_frame"] == "map"


async def test_a_rerun_decodes_only_changed_tiles_and_their_neighbours(tmp_path, service, decoder) -> None:
    client = await _layer(service, decoder)
    for key in (TileKey(0, 0), TileKey(1, 0), TileKey(2, 0), TileKey(5, 5)):
        await _write(client, key, _painted(key))
    options = ExportOptions(out=tmp_path / "export", png_levels=1)
    assert (await export_map(client, decoder, options)).decoded == 4
    again = await export_map(client, decoder, options)
    assert (again.decoded, again.changed) == (0, 0)
    assert "decoded 0" in again.line() and "4 unchanged" in again.line()

    moved = _painted(TileKey(0, 0))
    moved[0] = np.roll(moved[0], 4, axis=0)  # the divider moved 1.2 m north in tile (0, 0)
    await _write(client, TileKey(0, 0), moved)
    after = await export_map(client, decoder, options)
    assert (after.decoded, after.changed) == (2, 1)  # (0, 0) and its neighbour (1, 0); not (2, 0), not (5, 5)
    ds = xr.open_zarr(options.out / "map.zarr")
    assert float(ds["probability"].sel(x=5.0, y=DIVIDER_Y + 1.2, method="nearest")[0]) > 0.9


async def test_vectors_in_wgs84_where_the_world_has_a_georeference(tmp_path, service, decoder) -> None:
    client = await _layer(service, decoder)
    await _write(client, TileKey(0, 0), _painted(TileKey(0, 0)))
    # UTM zone 33's central meridian is 15° E: the map frame's origin sits on it.
    georef = GeoReference("+proj=utm +zone=33 +ellps=WGS84 +datum=WGS84 +units=m", (500000.0, 5800000.0))
    out = tmp_path / "export"
    await export_map(client, decoder, ExportOptions(out=out, georef=georef, png_levels=0))
    meta, _, wkb, fields = pyogrio.raw.read(out / "map.geojson")
    assert meta["crs"] == "EPSG:4326"
    lon, lat = shapely.get_coordinates(shapely.from_wkb(wkb)).T
    assert ((lon > 15.0) & (lon < 15.0 + 20 / 68000)).all()  # 0–19.2 m east of the meridian at 52° N
    assert ((lat > 52.0) & (lat < 52.6)).all()
    doc = json.loads((out / "map.geojson").read_text())
    assert doc["reference_frame"] == "WGS84" and doc["georef"]["proj"].startswith("+proj=utm")
    # the same vectors in map-frame metres beside it, for the web map (which has no projection library)
    planar = json.loads((out / "map-frame.geojson").read_text())
    assert planar["reference_frame"] == "map" and len(planar["features"]) == len(doc["features"])
    x, _ = shapely.get_coordinates(shapely.from_geojson(json.dumps(planar))).T
    assert ((x >= 0.0) & (x <= 19.2)).all()
    await export_map(client, decoder, ExportOptions(out=out, png_levels=0))  # again without: no stale copy is left
    assert not (out / "map-frame.geojson").exists()


async def test_another_models_layer_is_refused(tmp_path, service, decoder) -> None:
    _, http = await service()
    other = TileClient(http, "city", TINY_GRID, writer="v", model_id="nmp-0000000000000000", token=token("v", "write"))
    await other.ensure_map()
    await _write(other, TileKey(0, 0), _painted(TileKey(0, 0)))
    with pytest.raises(ExportError, match="checkpoint"):
        await export_map(other, decoder, ExportOptions(out=tmp_path / "export"))
