"""The fleet's map, decoded: a map layer's prior tiles through the model's decoder, written for people and GIS.

``nmp-client export-map`` reads a map layer from a tile service (``--server``, or an embedded one
over a local ``--store``) through :class:`~nmp.client.tiles.TileClient`, decodes each prior tile
with the decoder of the model that wrote it, and writes into ``--out``::

    manifest.json        what was exported: map, model, grid, and each tile's ETag and neighbourhood digest
    map.zarr/            class probabilities (class, y, x) float32, NaN where the prior is empty, with
                         x / y coordinate arrays (cell centres, map-frame metres): xarray.open_zarr reads it
    tiles/{z}/{x}/{y}.png  raster tiles for a viewer (tiles/tiles.json says how they lie), legend.png beside
    map.geojson          the vectorised map: dividers and boundaries as LineStrings, crossings as Polygons;
                         WGS84 longitude/latitude when the world has a georeference (``--world``), else map frame
    map-frame.geojson    with a georeference: the same vectors in map-frame metres (what the web map draws)
    palette.json/.css    the class colours (contract/palette.py)

Seams: a tile is decoded together with a halo of ``halo_cells`` from its eight neighbours and cropped
to itself, so the convolutions see across tile borders and the pieces join.

Incremental: a tile's decoding depends on its own bytes and the halo's, so each tile is keyed by a
digest of the ETags of its 3 × 3 neighbourhood (and the model and halo).  A re-run decodes only the
tiles whose digest changed: a tile that was written, and its neighbours.  The decoded tiles are kept
in ``cache/``; the Zarr array, PNG tiles and vectors are rebuilt from there.

Orientation: the decoder was trained on ego-aligned BEV features, and its sub-cell upsampling says where
inside a cell a line runs in the ego frame.  A tile holds the features resampled onto the map grid,
turned by the heading of the car that wrote them; each tile is decoded at ``orientations`` angles and the
decoding the decoder is surest of is kept (:func:`decode_windows`).  The resampling also blurs that
sub-cell detail, so thin dividers come out weaker than in the per-frame maps.
"""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import shapely
import torch
import torch.nn.functional as F
from PIL import Image
from shapely.geometry import mapping

from nmp.client.errors import ClientError
from nmp.client.inference import FrozenModel
from nmp.client.tiles import TileClient
from nmp.contract.geometry import BevSpec, GridSpec, TileKey
from nmp.contract.palette import BACKGROUND_RGB, colour_masks, with_legend, write_palette
from nmp.contract.scene import CLASSES
from nmp.evaluation.vectors import vectorize
from nmp.maps.vectors import MapElement
from nmp.maps.world import GeoReference

__all__ = ["ExportError", "ExportOptions", "ExportReport", "export_map", "load_probabilities"]

MANIFEST_VERSION = 1
BATCH_READ = 256  # the most tiles one batch read may name (contract.api.BatchReadRequest)
PNG_TILE_PX = 256
#: Vectorise in windows of this many cells a side (plus an overlap each side), so a city fits in memory.
VECTOR_WINDOW_PX = 2048
PLANAR_GEOJSON = "map-frame.geojson"  # a georeferenced export's vectors again, in map-frame metres
VECTOR_OVERLAP_PX = 128


class ExportError(ClientError):
    """The map cannot be exported (another model's layer, an empty map, a bad output folder)."""


@dataclass(frozen=True)
class ExportOptions:
    out: Path
    halo_cells: int = 8  # prior cells of each neighbour decoded with a tile (the decoder sees ~3 cells)
    threshold: float = 0.5  # a cell is on where its probability exceeds this (vectors), as in replay
    png_levels: int = 3  # zoom levels below the native one (each halves the resolution)
    georef: GeoReference | None = None
    batch: int = 4  # tiles decoded per forward pass (each ~0.3 GB of decoder activations at 1024² cells)
    orientations: int = 12  # angles each tile is decoded at, the surest kept (decode_windows); 1: as it lies


@dataclass
class ExportReport:
    map_id: str
    tiles: int = 0
    decoded: int = 0  # tiles decoded in this run (changed, or next to a change)
    changed: int = 0  # of those, tiles whose own ETag changed (or that are new)
    removed: int = 0
    elements: dict[str, int] = field(default_factory=dict)
    written: list[str] = field(default_factory=list)

    def line(self) -> str:
        return (
            f"map {self.map_id}: {self.tiles} tiles, decoded {self.decoded} ({self.changed} changed or new, "
            f"{self.decoded - self.changed} beside a change), {self.tiles - self.decoded} unchanged"
            + (f", {self.removed} removed" if self.removed else "")
        )


def _neighbours(key: TileKey) -> list[TileKey]:
    return [TileKey(key.tx + dx, key.ty + dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]


def _digest(key: TileKey, etags: dict[TileKey, str], salt: str) -> str:
    h = hashlib.sha256(salt.encode())
    for n in _neighbours(key):
        h.update(f"{n.tx},{n.ty}={etags.get(n, '')};".encode())
    return h.hexdigest()[:32]


class _Manifest:
    """``manifest.json``: the export's identity and, per tile, the ETag and neighbourhood digest it was decoded at."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.meta: dict[str, Any] = {}
        self.tiles: dict[TileKey, dict[str, Any]] = {}
        if path.is_file():
            doc = json.loads(path.read_text())
            if doc.get("version") == MANIFEST_VERSION:
                self.meta = {k: v for k, v in doc.items() if k != "tiles"}
                self.tiles = {
                    TileKey(t["tx"], t["ty"]): {k: t[k] for k in t if k not in ("tx", "ty")} for t in doc["tiles"]
                }

    def save(self, meta: dict[str, Any]) -> None:
        tiles = [{"tx": k.tx, "ty": k.ty, **v} for k, v in sorted(self.tiles.items())]
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"version": MANIFEST_VERSION, **meta, "tiles": tiles}, indent=1))
        tmp.replace(self.path)


def _cache_path(out: Path, key: TileKey) -> Path:
    return out / "cache" / f"{key.tx}_{key.ty}.npy"


def load_probabilities(out: Path, key: TileKey) -> np.ndarray:
    """A decoded tile of an export: ``3 × sT × sT`` float32 probabilities (rows = map y ascending), NaN where empty."""
    return np.load(_cache_path(out, key)).astype(np.float32)


def _rotate(images: torch.Tensor, theta: float) -> torch.Tensor:
    """``B × C × N × N`` turned by ``theta`` radians about their centre (bilinear; zeros outside)."""
    c, s = math.cos(theta), math.sin(theta)
    affine = torch.tensor([[c, -s, 0.0], [s, c, 0.0]], dtype=images.dtype).expand(images.shape[0], 2, 3)
    grid = F.affine_grid(affine, list(images.shape), align_corners=False)
    return F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def rotation_halo(tile_cells: int) -> int:
    """The halo that keeps a tile inside its window at any turn: (√2 − 1)/2 of the tile, and a cell."""
    return math.ceil((math.sqrt(2) - 1) / 2 * tile_cells) + 1


@torch.inference_mode()
def decode_windows(
    model: FrozenModel, windows: np.ndarray, halo: int, *, orientations: int = 12
) -> tuple[np.ndarray, list[float]]:
    """``B × P × (T+2h) × (T+2h)`` prior windows → ``B × 3 × sT × sT`` probabilities of the middle tiles.

    The decoder learnt on ego-aligned features: its sub-cell upsampling says where inside a cell a line
    runs in the frame of the car that saw it, and a tile holds those features resampled onto the map
    grid, turned by that car's heading.  So each window is turned by ``orientations`` evenly spaced
    angles (1: only as it lies), decoded, turned back, and the decoding the decoder is surest of (lowest
    mean binary entropy over the observed cells) is kept.  Returns the probabilities and the angle
    (degrees) chosen per tile.  With more than one orientation, ``halo`` should be at least
    :func:`rotation_halo` so the turned window still covers its tile.

    Cells whose prior is empty (all channels zero) come out NaN: nothing was seen there.
    """
    net = model.net
    s = net.config.gt_scale
    t = windows.shape[-1] - 2 * halo
    empty = ~np.any(windows[:, :, halo : halo + t, halo : halo + t] != 0, axis=1)
    empty = empty.repeat(s, axis=1).repeat(s, axis=2)
    feats = torch.from_numpy(windows[:, : net.config.channels].astype(np.float32))
    best: np.ndarray | None = None
    best_entropy = np.full(len(windows), np.inf)
    chosen = np.zeros(len(windows))
    for k in range(orientations):
        theta = 2 * math.pi * k / orientations
        logits = net.decode(feats if k == 0 else _rotate(feats, theta))
        probs = torch.sigmoid(logits) if k == 0 else _rotate(torch.sigmoid(logits), -theta)
        probs = probs.numpy()[:, :, s * halo : s * (halo + t), s * halo : s * (halo + t)]
        q = np.clip(probs, 1e-6, 1 - 1e-6)
        entropy = -(q * np.log(q) + (1 - q) * np.log(1 - q)).sum(axis=1)  # B × sT × sT
        mean = np.where(empty, 0.0, entropy).sum(axis=(1, 2)) / np.maximum((~empty).sum(axis=(1, 2)), 1)
        better = mean < best_entropy - 1e-9  # ties keep the earlier angle: as it lies first
        best = probs.copy() if best is None else np.where(better[:, None, None, None], probs, best)
        best_entropy, chosen = np.where(better, mean, best_entropy), np.where(better, np.degrees(theta), chosen)
    assert best is not None
    return np.where(empty[:, None], np.nan, best).astype(np.float32), [round(float(a), 1) for a in chosen]


def _window(key: TileKey, tiles: dict[TileKey, np.ndarray], grid: GridSpec, halo: int) -> np.ndarray:
    t = grid.tile_cells
    big = np.zeros((grid.channels, 3 * t, 3 * t), dtype=np.float32)
    for n in _neighbours(key):
        tile = tiles.get(n)
        if tile is not None:
            r, c = (n.ty - key.ty + 1) * t, (n.tx - key.tx + 1) * t
            big[:, r : r + t, c : c + t] = tile
    return big[:, t - halo : 2 * t + halo, t - halo : 2 * t + halo]


async def _fetch(client: TileClient, keys: Iterable[TileKey]) -> dict[TileKey, np.ndarray]:
    keys = sorted(set(keys))
    out: dict[TileKey, np.ndarray] = {}
    for i in range(0, len(keys), BATCH_READ):
        for key, fetched in (await client.read(keys[i : i + BATCH_READ])).items():
            if fetched.tile is not None:
                out[key] = fetched.tile
    return out


async def export_map(client: TileClient, model: FrozenModel, options: ExportOptions, *, progress=None) -> ExportReport:
    """Decode the map layer of ``client`` (only what changed since the last export in ``options.out``) and write it.

    ``client.grid`` is replaced by the layer's own grid.  ``progress(n)`` is called as tiles are decoded.
    """
    out = options.out
    info = await client.map_info()
    cfg = info.config
    if cfg.model is not None and cfg.model != model.model_id:
        raise ExportError(
            f"map {client.map_id!r} holds the features of model {cfg.model}, the checkpoint is {model.model_id}:"
            " pass --checkpoint with the model that wrote it"
        )
    grid = GridSpec(cfg.resolution_m, cfg.tile_cells, cfg.channels)
    if grid.channels != model.channels or not math.isclose(grid.resolution_m, model.bev.resolution_m):
        raise ExportError(f"map {client.map_id!r} has grid {grid}, the model reads {model.channels} channels")
    client.grid = grid
    etags = {TileKey(e.tx, e.ty): e.etag for e in await client.listing()}
    report = ExportReport(client.map_id, tiles=len(etags))
    if not etags:
        raise ExportError(f"map {client.map_id!r} has no tiles yet: nothing to export")

    (out / "cache").mkdir(parents=True, exist_ok=True)
    manifest = _Manifest(out / "manifest.json")
    halo = options.halo_cells if options.orientations == 1 else max(options.halo_cells, rotation_halo(grid.tile_cells))
    halo = min(halo, grid.tile_cells)  # the window is the 3 × 3 neighbourhood
    salt = f"{model.model_id}|halo={halo}|orientations={options.orientations}"
    if manifest.meta.get("salt") != salt:
        manifest.tiles = {}  # another model or halo: everything is decoded again
    digests = {k: _digest(k, etags, salt) for k in etags}
    todo = sorted(
        k for k in etags if manifest.tiles.get(k, {}).get("digest") != digests[k] or not _cache_path(out, k).is_file()
    )
    report.decoded = len(todo)
    report.changed = sum(manifest.tiles.get(k, {}).get("etag") != etags[k] for k in todo)
    removed = [k for k in manifest.tiles if k not in etags]
    report.removed = len(removed)
    for k in removed:
        _cache_path(out, k).unlink(missing_ok=True)
        del manifest.tiles[k]

    # Decode in groups, fetching each group's tiles and their neighbours (a city need not fit in memory).
    group = max(options.batch * 16, 1)
    for start in range(0, len(todo), group):
        keys = todo[start : start + group]
        tiles = await _fetch(client, {n for k in keys for n in _neighbours(k) if n in etags})
        for b in range(0, len(keys), options.batch):
            part = keys[b : b + options.batch]
            windows = np.stack([_window(k, tiles, grid, halo) for k in part])
            probs, angles = decode_windows(model, windows, halo, orientations=options.orientations)
            for k, tile_probs, angle in zip(part, probs, angles):
                np.save(_cache_path(out, k), tile_probs.astype(np.float16))
                manifest.tiles[k] = {"etag": etags[k], "digest": digests[k], "orientation_deg": angle}
            if progress is not None:
                progress(len(part))

    scale = model.net.config.gt_scale
    meta = {
        "map_id": client.map_id,
        "model": model.model_id,
        "salt": salt,
        "resolution_m": grid.resolution_m / scale,
        "prior_resolution_m": grid.resolution_m,
        "tile_cells": grid.tile_cells * scale,
        "halo_cells": halo,
        "orientations": options.orientations,
        "threshold": options.threshold,
        "georef": None
        if options.georef is None
        else {"proj": options.georef.proj, "origin_m": options.georef.origin_m},
    }
    keys = sorted(etags)
    changed = set(todo)
    report.written.append(str(_write_zarr(out, keys, changed, meta, grid, scale, bool(removed))))
    st, r = grid.tile_cells * scale, grid.resolution_m / scale
    report.written.append(str(_write_png_tiles(out, keys, changed | set(removed), meta, st, r, options.png_levels)))
    elements = _vectorize(out, keys, st, r, options.threshold)
    report.elements = {c: sum(el.label == c for el in elements) for c in CLASSES}
    report.written.append(str(_write_geojson(out / "map.geojson", elements, meta, options.georef)))
    planar = out / PLANAR_GEOJSON
    if options.georef is not None:  # the web map draws the map frame (it has no projection library)
        report.written.append(str(_write_geojson(planar, elements, meta, None)))
    else:
        planar.unlink(missing_ok=True)  # map.geojson is in the map frame itself
    report.written += [str(p) for p in write_palette(out)]
    with_legend(np.zeros((1, 1, 3), np.uint8)).save(out / "legend.png")
    manifest.save(meta)
    return report


# ---- Zarr -----------------------------------------------------------------------------------------------------


def _write_zarr(
    out: Path, keys: Sequence[TileKey], changed: set[TileKey], meta: dict, grid: GridSpec, scale: int, removed: bool
) -> Path:
    """``map.zarr``: one chunk per tile; rewritten in place for changed tiles while the extent stays the same."""
    import zarr

    path = out / "map.zarr"
    tx0, ty0 = min(k.tx for k in keys), min(k.ty for k in keys)
    tx1, ty1 = max(k.tx for k in keys), max(k.ty for k in keys)
    st = grid.tile_cells * scale
    r = grid.resolution_m / scale
    shape = (len(CLASSES), (ty1 - ty0 + 1) * st, (tx1 - tx0 + 1) * st)
    extent = [tx0, ty0, tx1, ty1]
    try:
        root = zarr.open_group(path, mode="r+")
        probs = root["probability"]
        fresh = probs.shape != shape or root.attrs.get("tile_extent") != extent or removed
    except (FileNotFoundError, KeyError, ValueError, zarr.errors.BaseZarrError):
        fresh = True
    if fresh:
        root = zarr.open_group(path, mode="w")
        probs = root.create_array(
            "probability",
            shape=shape,
            chunks=(len(CLASSES), st, st),
            dtype="float32",
            fill_value=np.nan,
            dimension_names=("class", "y", "x"),
            attributes={
                "long_name": "class probability (decoded prior)",
                "units": "1",
                "classes": list(CLASSES),
                "flag_meanings": " ".join(CLASSES),
            },
        )
        x0, y0 = tx0 * grid.tile_size_m, ty0 * grid.tile_size_m
        xs = x0 + (np.arange(shape[2]) + 0.5) * r
        ys = y0 + (np.arange(shape[1]) + 0.5) * r
        axis = {"units": "m", "reference_frame": "map" if meta["georef"] is None else "map (see georef)"}
        root.create_array(
            "x", data=xs, dimension_names=("x",), attributes={**axis, "long_name": "x (east), cell centre"}
        )
        root.create_array(
            "y", data=ys, dimension_names=("y",), attributes={**axis, "long_name": "y (north), cell centre"}
        )
        root.create_array(
            "class",
            data=np.arange(len(CLASSES), dtype=np.int8),
            dimension_names=("class",),
            attributes={"flag_values": list(range(len(CLASSES))), "flag_meanings": " ".join(CLASSES)},
        )
        changed = set(keys)
    root.attrs.update({**meta, "tile_extent": extent, "classes": list(CLASSES)})
    for k in keys:
        if k in changed:
            row, col = (k.ty - ty0) * st, (k.tx - tx0) * st
            probs[:, row : row + st, col : col + st] = load_probabilities(out, k)
    with warnings.catch_warnings():  # consolidated metadata is a zarr-python extension of v3; xarray reads it first
        warnings.simplefilter("ignore", category=UserWarning)
        zarr.consolidate_metadata(path)
    return path


# ---- PNG tiles ------------------------------------------------------------------------------------------------


class _Mosaic:
    """Crops of the decoded map on its global grid of decoded cells.

    Cell ``(I, J)`` covers ``y ∈ [I·r, (I+1)·r)`` and ``x ∈ [J·r, (J+1)·r)``; tile ``(tx, ty)`` holds
    ``I ∈ [ty·st, (ty+1)·st)``, ``J ∈ [tx·st, (tx+1)·st)``.
    """

    def __init__(self, out: Path, keys: Sequence[TileKey], st: int) -> None:
        self.out, self.keys, self.st = out, list(keys), st

    def tiles_in(self, rows: tuple[int, int], cols: tuple[int, int]) -> list[TileKey]:
        st = self.st
        return [
            k
            for k in self.keys
            if k.ty * st < rows[1] and (k.ty + 1) * st > rows[0] and k.tx * st < cols[1] and (k.tx + 1) * st > cols[0]
        ]

    def crop(self, rows: tuple[int, int], cols: tuple[int, int]) -> np.ndarray:
        """``3 × (rows) × (cols)`` float32, rows = y ascending, NaN where nothing is decoded."""
        st = self.st
        out = np.full((len(CLASSES), rows[1] - rows[0], cols[1] - cols[0]), np.nan, dtype=np.float32)
        for k in self.tiles_in(rows, cols):
            r0, r1 = max(rows[0], k.ty * st), min(rows[1], (k.ty + 1) * st)
            c0, c1 = max(cols[0], k.tx * st), min(cols[1], (k.tx + 1) * st)
            tile = load_probabilities(self.out, k)
            out[:, r0 - rows[0] : r1 - rows[0], c0 - cols[0] : c1 - cols[0]] = tile[
                :, r0 - k.ty * st : r1 - k.ty * st, c0 - k.tx * st : c1 - k.tx * st
            ]
        return out


def _rgba(probs: np.ndarray) -> np.ndarray:
    """``3 × H × W`` (rows = y ascending, NaN = empty) → ``H × W × 4`` uint8, north up, empty transparent."""
    seen = ~np.isnan(probs).all(axis=0)
    rgb = colour_masks(probs)
    alpha = np.where(seen, 255, 0).astype(np.uint8)
    rgb[~seen] = BACKGROUND_RGB
    return np.dstack([rgb, alpha])[::-1]


def _png_range(key: TileKey, st: int) -> tuple[range, range]:
    """The native-zoom PNG tiles (x, y) that prior tile ``key`` overlaps (x east, y south: slippy-map rows)."""
    n = PNG_TILE_PX
    xs = range((key.tx * st) // n, ((key.tx + 1) * st - 1) // n + 1)
    ys = range(-(((key.ty + 1) * st - 1) // n) - 1, -((key.ty * st) // n) - 1 + 1)
    return xs, ys


def _write_png_tiles(
    out: Path, keys: Sequence[TileKey], changed: set[TileKey], meta: dict, st: int, resolution_m: float, levels: int
) -> Path:
    """``tiles/{z}/{x}/{y}.png``: at z = ``levels`` one pixel per decoded cell; each level below from its four children.

    Only the tiles over ``changed`` prior tiles, and their parents, are drawn again.
    """
    root = out / "tiles"
    n = PNG_TILE_PX
    mosaic = _Mosaic(out, keys, st)
    dirty = {(x, y) for k in changed for xs, ys in [_png_range(k, st)] for x in xs for y in ys}
    for z in range(levels, -1, -1):
        for x, y in sorted(dirty):
            target = root / str(z) / str(x) / f"{y}.png"
            if z == levels:
                rows, cols = (-(y + 1) * n, -y * n), (x * n, (x + 1) * n)
                img = _rgba(mosaic.crop(rows, cols)) if mosaic.tiles_in(rows, cols) else None
            else:
                img = _from_children(root / str(z + 1), x, y)
            if img is None or not img[..., 3].any():
                target.unlink(missing_ok=True)
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(img, mode="RGBA").save(target, optimize=True)
        dirty = {(x // 2, y // 2) for x, y in dirty}
    tile_m = n * resolution_m
    doc = {
        "tilejson": "3.0.0",
        "name": meta["map_id"],
        "scheme": "xyz",
        "tiles": ["{z}/{x}/{y}.png"],
        "tile_size": n,
        "minzoom": 0,
        "maxzoom": levels,
        "crs": "map frame (x east, y north, metres); not Web Mercator",
        "layout": (
            f"tile (x, y) at zoom z covers map x in [x*L, (x+1)*L) and y in [-(y+1)*L, -y*L), "
            f"L = {tile_m:g} m * 2^({levels} - z); rows run north to south; transparent = no prior"
        ),
        "metres_per_pixel_at_maxzoom": resolution_m,
        "bounds_m": [
            min(k.tx for k in keys) * st * resolution_m,
            min(k.ty for k in keys) * st * resolution_m,
            (max(k.tx for k in keys) + 1) * st * resolution_m,
            (max(k.ty for k in keys) + 1) * st * resolution_m,
        ],
        "legend": "../legend.png",
        "palette": "../palette.json",
        "model": meta["model"],
    }
    (root / "tiles.json").write_text(json.dumps(doc, indent=2))
    return root


def _from_children(level: Path, x: int, y: int) -> np.ndarray | None:
    """A tile from its four children one zoom finer, each ``2 × 2`` block → its most visible pixel."""
    n = PNG_TILE_PX
    big = np.zeros((2 * n, 2 * n, 4), dtype=np.uint8)
    found = False
    for dx in (0, 1):
        for dy in (0, 1):
            path = level / str(2 * x + dx) / f"{2 * y + dy}.png"
            if path.is_file():
                with Image.open(path) as im:
                    big[dy * n : (dy + 1) * n, dx * n : (dx + 1) * n] = np.asarray(im.convert("RGBA"))
                found = True
    return _max_downsample(big, 2) if found else None


def _max_downsample(rgba: np.ndarray, f: int) -> np.ndarray:
    """Each ``f × f`` block → its most opaque, most saturated pixel: an averaging filter would fade thin lines away."""
    h, w = rgba.shape[0] // f, rgba.shape[1] // f
    blocks = rgba[: h * f, : w * f].reshape(h, f, w, f, 4).transpose(0, 2, 1, 3, 4).reshape(h, w, f * f, 4)
    rgb = blocks[..., :3].astype(np.int16)
    score = blocks[..., 3].astype(np.int32) * 4 + (rgb.max(axis=-1) - rgb.min(axis=-1))
    pick = score.argmax(axis=-1)
    return np.take_along_axis(blocks, pick[..., None, None], axis=2)[:, :, 0]


# ---- vectors --------------------------------------------------------------------------------------------------


def _vectorize(out: Path, keys: Sequence[TileKey], st: int, resolution_m: float, threshold: float) -> list[MapElement]:
    """Map-frame elements of the whole map, vectorised in overlapping windows of ``VECTOR_WINDOW_PX`` cells.

    An element belongs to the window whose core holds its representative point, so none is written twice;
    a line longer than a window's overlap may be cut where two windows meet.
    """
    mosaic = _Mosaic(out, keys, st)
    n, pad, r = VECTOR_WINDOW_PX, VECTOR_OVERLAP_PX, resolution_m
    cores = sorted({(i, j) for k in keys for i in _spans(k.ty, st, n) for j in _spans(k.tx, st, n)})
    elements: list[MapElement] = []
    for wi, wj in cores:
        rows, cols = (wi * n - pad, (wi + 1) * n + pad), (wj * n - pad, (wj + 1) * n + pad)
        if not mosaic.tiles_in(rows, cols):
            continue
        probs = np.nan_to_num(mosaic.crop(rows, cols))
        bev = BevSpec((cols[0] * r, cols[1] * r), (rows[0] * r, rows[1] * r), r)
        core = shapely.box(wj * n * r, wi * n * r, (wj + 1) * n * r, (wi + 1) * n * r)
        for el in vectorize(probs, bev, threshold=threshold):
            if core.covers(el.geometry.representative_point()):
                elements.append(el)
    return elements


def _spans(t: int, st: int, n: int) -> range:
    """Windows of ``n`` cells that tile index ``t`` (of ``st`` cells) overlaps."""
    return range((t * st) // n, ((t + 1) * st - 1) // n + 1)


def _write_geojson(path: Path, elements: Sequence[MapElement], meta: dict, georef: GeoReference | None) -> Path:
    """RFC 7946 in WGS84 when ``georef`` places the map on the Earth; else map-frame metres (a planar layer)."""
    features = []
    for el in elements:
        geom = el.geometry
        if georef is not None:
            geom = shapely.set_precision(shapely.transform(geom, georef.to_lonlat), 1e-8)
        else:
            geom = shapely.set_precision(geom, 0.001)
        props = {"class": el.label, "score": round(float(el.score), 4), "map_id": meta["map_id"]}
        features.append({"type": "Feature", "geometry": mapping(geom), "properties": props})
    doc = {
        "type": "FeatureCollection",
        "map_id": meta["map_id"],
        "model": meta["model"],
        "reference_frame": "WGS84" if georef is not None else "map",
        "features": features,
    }
    if georef is not None:
        doc["georef"] = {"proj": georef.proj, "origin_m": list(georef.origin_m)}
    path.write_text(json.dumps(doc))
    return path
