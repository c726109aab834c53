"""The ground texture of a world: albedo and wetness of every point of the ground plane.

The world is cut into square texture tiles fixed in the map frame (``tile_texels`` × ``tile_texels``
texels of ``texel_m``).  A tile is drawn on demand with PIL — material ids at twice the texel
resolution, coloured and box-filtered down (anti-aliasing) — given world-anchored noise (so the
same asphalt looks the same on every traversal and no seam shows at tile borders), turned into a
mip pyramid and cached.  A renderer asks for a :class:`Mosaic` around the car and samples it
trilinearly: the farther and more grazing the view, the coarser (blurrier) the mip level.

Texel layout follows :mod:`sim.raster`: ``[row, col]`` covers ``y0 + row·texel``, ``x0 + col·texel``.
Channels: RGB albedo (display space, 0–255) and A = how much a wet surface mirrors (0–255).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw
from shapely.geometry import Polygon

from nmp.maps.raster import Affine2, SpatialIndex, dash_segments, draw_polygons, draw_polylines
from nmp.maps.world import World

__all__ = ["Mosaic", "WorldTexture", "value_noise", "zebra_stripes"]

# Material ids drawn into the id raster, in painting order.
GRASS, SIDEWALK, ASPHALT, CURB, PAINT = range(5)
#                      R    G    B   mirror
_PALETTE = np.array(
    [
        [84, 104, 58, 10],  # grass / verge
        [150, 148, 142, 60],  # concrete sidewalk
        [78, 78, 80, 150],  # asphalt
        [176, 174, 168, 70],  # curb stone
        [222, 222, 214, 110],
    ],  # lane and crossing paint
    dtype=np.float32,
)
_PALETTE_U8 = _PALETTE.astype(np.uint8)
_GRAIN_U8 = np.array([10, 9, 5, 12, 8], dtype=np.uint8)  # per-texel noise σ per material (0–255)
# 256-entry lookup tables (material id → R, G, B, mirror, grain) for ``Image.point``.
_LUTS = [[int(v) for v in np.pad(channel, (0, 256 - len(channel)))] for channel in (*_PALETTE_U8.T, _GRAIN_U8)]

LANE_PAINT_M = 0.15
CURB_M = 0.3
SIDEWALK_M = 3.0  # on each side of a boundary line (the road surface covers the inner side)
DASH_M, GAP_M = 3.0, 6.0
STRIPE_M, STRIPE_GAP_M, STRIPE_INSET_M = 0.5, 0.5, 0.25


def _hash2(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic pseudo-random values in [0, 1) for integer lattice points (a 32-bit integer mix)."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ (seed * 83492791 + 0x9E3779B9)
    h = h & 0xFFFFFFFF
    h = ((h >> 16) ^ h) * 0x45D9F3B & 0xFFFFFFFF
    h = ((h >> 16) ^ h) * 0x45D9F3B & 0xFFFFFFFF
    h = (h >> 16) ^ h
    return (h & 0xFFFFFF).astype(np.float32) / float(1 << 24)


def value_noise(x: np.ndarray, y: np.ndarray, cell_m: float, seed: int = 0) -> np.ndarray:
    """Smooth noise in [0, 1) anchored in the map frame (bilinear over a lattice of ``cell_m``)."""
    fx, fy = np.asarray(x) / cell_m, np.asarray(y) / cell_m
    ix, iy = np.floor(fx), np.floor(fy)
    tx, ty = fx - ix, fy - iy
    tx, ty = tx * tx * (3 - 2 * tx), ty * ty * (3 - 2 * ty)  # smoothstep: no creases along lattice lines
    a, b, c, d = _corner_hashes(ix, iy, seed)
    return ((a * (1 - tx) + b * tx) * (1 - ty) + (c * (1 - tx) + d * tx) * ty).astype(np.float32)


def _corner_hashes(ix: np.ndarray, iy: np.ndarray, seed: int) -> tuple[np.ndarray, ...]:
    """``_hash2`` at the four lattice corners ``(ix, iy)``, ``(ix+1, iy)``, ``(ix, iy+1)``, ``(ix+1, iy+1)``.

    Points are many and the lattice cells they fall in few (the ground around the car, a tile), so
    hash the covering block of the lattice once and gather from it: the same values, several times cheaper.
    """
    if ix.size:
        x0, x1, y0, y1 = ix.min(), ix.max(), iy.min(), iy.max()
        nx, ny = x1 - x0 + 2, y1 - y0 + 2
        if np.isfinite([nx, ny]).all() and nx * ny < ix.size:
            table = _hash2(np.arange(x0, x1 + 2)[None, :], np.arange(y0, y1 + 2)[:, None], seed).ravel()
            k = ((iy - y0) * nx + (ix - x0)).astype(np.int64)
            n = int(nx)
            return table.take(k), table.take(k + 1), table.take(k + n), table.take(k + n + 1)
    return _hash2(ix, iy, seed), _hash2(ix + 1, iy, seed), _hash2(ix, iy + 1, seed), _hash2(ix + 1, iy + 1, seed)


class _RoadSegments:
    """Every segment of the road graph, for "which way does the road run here?" lookups."""

    def __init__(self, world: World) -> None:
        segs = [np.stack([e.centerline[:-1], e.centerline[1:]], axis=1) for e in world.edges if len(e.centerline) > 1]
        self._segs = np.concatenate(segs) if segs else np.zeros((0, 2, 2))

    def direction_near(self, p: np.ndarray) -> np.ndarray | None:
        """Unit direction of the segment closest to point ``p``; ``None`` without a graph."""
        if not len(self._segs):
            return None
        a, ab = self._segs[:, 0], self._segs[:, 1] - self._segs[:, 0]
        t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0, 1)
        k = int(np.argmin(np.linalg.norm(a + ab * t[:, None] - p, axis=1)))
        return ab[k] / max(float(np.linalg.norm(ab[k])), 1e-12)


def zebra_stripes(polygon: np.ndarray, road_dir: np.ndarray | None = None) -> list[np.ndarray]:
    """The white bars of a zebra crossing: bars parallel to the traffic, repeated across the road.

    ``road_dir`` is the traffic direction; without it the crossing's long side is taken as the
    walking direction (a crossing spans the road).
    """
    poly = Polygon(polygon).buffer(0)
    if poly.is_empty or poly.area < 1e-6:
        return []
    if road_dir is None:
        rect = np.asarray(poly.minimum_rotated_rectangle.exterior.coords)[:4]
        e1, e2 = rect[1] - rect[0], rect[2] - rect[1]
        walk = e1 if np.linalg.norm(e1) >= np.linalg.norm(e2) else e2
    else:
        walk = np.array([-road_dir[1], road_dir[0]])
    walk = walk / np.linalg.norm(walk)
    along = np.array([-walk[1], walk[0]])
    inner = poly.buffer(-STRIPE_INSET_M)
    if inner.is_empty:
        return []
    pts = np.asarray(poly.exterior.coords)
    s, t = pts @ walk, pts @ along
    out = []
    period = STRIPE_M + STRIPE_GAP_M
    for k in range(int(math.ceil((s.max() - s.min()) / period)) + 1):
        s0 = s.min() + STRIPE_INSET_M + k * period
        corners = [(s0, t.min() - 1), (s0 + STRIPE_M, t.min() - 1), (s0 + STRIPE_M, t.max() + 1), (s0, t.max() + 1)]
        bar = Polygon([tuple(a * walk + b * along) for a, b in corners])
        piece = inner.intersection(bar)
        for g in getattr(piece, "geoms", [piece]):
            if isinstance(g, Polygon) and not g.is_empty:
                out.append(np.asarray(g.exterior.coords))
    return out


@dataclass
class Mosaic:
    """Texture levels around the car: ``levels[L]`` is ``(H/2^L, W/2^L, 4)`` uint8, texel ``texel_m·2^L``."""

    levels: list[np.ndarray]
    x0: float
    y0: float
    texel_m: float

    def sample(self, x: np.ndarray, y: np.ndarray, lod: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Trilinear lookup at map points ``(N,)`` and mip level ``lod`` ``(N,)`` → ``(N, 4)`` float32, inside mask."""
        c0 = (x - self.x0) / self.texel_m - 0.5
        r0 = (y - self.y0) / self.texel_m - 0.5
        h, w = self.levels[0].shape[:2]
        inside = (c0 >= 0) & (c0 <= w - 1) & (r0 >= 0) & (r0 <= h - 1)
        lod = np.clip(lod, 0, len(self.levels) - 1)
        lo = np.floor(lod).astype(np.int64)
        frac = (lod - lo).astype(np.float32)[:, None]
        out = np.zeros((x.size, 4), dtype=np.float32)
        for level in np.unique(lo):
            sel = np.flatnonzero(lo == level)
            a = self._bilinear(int(level), c0[sel], r0[sel])
            if level + 1 < len(self.levels):
                b = self._bilinear(int(level) + 1, c0[sel], r0[sel])
                a = a + (b - a) * frac[sel]
            out[sel] = a
        return out, inside

    def _bilinear(self, level: int, c0: np.ndarray, r0: np.ndarray) -> np.ndarray:
        tex = self.levels[level]
        scale = 2.0**level
        c = (c0 + 0.5) / scale - 0.5
        r = (r0 + 0.5) / scale - 0.5
        h, w = tex.shape[:2]
        c = np.clip(c, 0, w - 1.001)
        r = np.clip(r, 0, h - 1.001)
        ci, ri = c.astype(np.int64), r.astype(np.int64)
        fc, fr = (c - ci).astype(np.float32)[:, None], (r - ri).astype(np.float32)[:, None]
        # One RGBA texel is one uint32: a flat ``take`` gathers it ~4× faster than 2-D fancy indexing.
        texels = np.ascontiguousarray(tex).view(np.uint32).reshape(-1)
        i = ri * w + ci

        def at(k: np.ndarray) -> np.ndarray:
            return texels.take(k).view(np.uint8).reshape(-1, 4).astype(np.float32)

        t00, t01, t10, t11 = at(i), at(i + 1), at(i + w), at(i + w + 1)
        top = t00 + (t01 - t00) * fc
        bottom = t10 + (t11 - t10) * fc
        return top + (bottom - top) * fr


class WorldTexture:
    """Cached, mip-mapped ground texture of one world."""

    def __init__(
        self,
        world: World,
        *,
        texel_m: float = 0.0625,
        tile_texels: int = 512,
        levels: int = 7,
        cache_tiles: int = 64,
        seed: int = 0,
    ) -> None:
        if tile_texels % (1 << (levels - 1)):
            raise ValueError("tile_texels must be divisible by 2**(levels-1)")
        self.texel_m, self.tile_texels, self.n_levels, self.seed = texel_m, tile_texels, levels, seed
        self.tile_m = texel_m * tile_texels
        boundaries = [ln.points for ln in world.boundaries]
        solid = [ln.points for ln in world.dividers if not ln.dashed]
        dashes = [d for ln in world.dividers if ln.dashed for d in dash_segments(ln.points, DASH_M, GAP_M)]
        roads = _RoadSegments(world)
        stripes = [s for poly in world.crossings for s in zebra_stripes(poly, roads.direction_near(poly.mean(axis=0)))]
        self._layers = [  # (material, index, kind, stroke width in metres), in painting order
            (SIDEWALK, SpatialIndex(boundaries, SIDEWALK_M), "line", 2 * SIDEWALK_M),
            (ASPHALT, SpatialIndex(world.road_surface), "polygon", 0.0),
            (CURB, SpatialIndex(boundaries, CURB_M), "line", CURB_M),
            (PAINT, SpatialIndex(solid + dashes, LANE_PAINT_M), "line", LANE_PAINT_M),
            (PAINT, SpatialIndex(stripes), "polygon", 0.0),
        ]
        self._cache: OrderedDict[tuple[int, int], list[np.ndarray]] = OrderedDict()
        self._cache_tiles = cache_tiles
        self._last: tuple[tuple[int, int, int, int], Mosaic] | None = None

    def tile(self, tx: int, ty: int) -> list[np.ndarray]:
        """Mip pyramid of tile ``(tx, ty)``, covering ``x ∈ [tx·tile_m, (tx+1)·tile_m)`` (same for y)."""
        key = (tx, ty)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        pyramid = self._draw_tile(tx, ty)
        self._cache[key] = pyramid
        if len(self._cache) > self._cache_tiles:
            self._cache.popitem(last=False)
        return pyramid

    def _draw_tile(self, tx: int, ty: int) -> list[np.ndarray]:
        n, fine = self.tile_texels, self.texel_m / 2
        x0, y0 = tx * self.tile_m, ty * self.tile_m
        x1, y1 = x0 + self.tile_m, y0 + self.tile_m
        ids = Image.new("L", (2 * n, 2 * n), GRASS)
        draw = ImageDraw.Draw(ids)
        to_px = Affine2.for_axis_aligned(x0, y0, fine)
        for material, index, kind, width_m in self._layers:
            shapes = index.query(x0, y0, x1, y1)
            if kind == "line":
                draw_polylines(draw, shapes, to_px, round(width_m / fine), fill=material)
            else:
                draw_polygons(draw, shapes, to_px, fill=material)
        # Colour at 2× and box-filter down (PIL's reduce is a C box filter): anti-aliased texels.
        # Material → colour through PIL lookup tables (C), not a numpy gather over 1 M texels.
        red, green, blue, mirror, grain = (ids.point(lut).reduce(2) for lut in _LUTS)
        rgb = np.asarray(Image.merge("RGB", (red, green, blue)), dtype=np.float32)
        grain = np.asarray(grain, dtype=np.float32)
        # Large blotches (repairs, dirt, wear), world-anchored so tiles join without seams, on a coarse
        # lattice upsampled (cheap); fine grain per texel from a per-tile seeded generator.
        m = n // 4
        cx = x0 + (np.arange(m) + 0.5) * self.texel_m * 4
        cy = y0 + (np.arange(m) + 0.5) * self.texel_m * 4
        gx, gy = np.meshgrid(cx, cy)
        blotch = 0.82 + 0.3 * value_noise(gx, gy, 6.0, self.seed) + 0.12 * value_noise(gx, gy, 1.3, self.seed + 1)
        blotch = np.asarray(Image.fromarray(blotch.astype(np.float32), mode="F").resize((n, n), Image.BILINEAR))
        rng = np.random.default_rng([self.seed, tx & 0xFFFFFFFF, ty & 0xFFFFFFFF])
        rgb *= blotch[..., None]
        rgb += rng.standard_normal((n, n, 1), dtype=np.float32) * grain[..., None]
        rgb += rng.standard_normal((n, n, 3), dtype=np.float32) * 2.0
        base = Image.merge("RGBA", [*Image.fromarray(np.clip(rgb, 0, 255).round().astype(np.uint8)).split(), mirror])
        # Mip levels by repeated 2× box filter; channels kept separate so alpha is not premultiplied.
        bands = list(base.split())
        levels = [np.asarray(base)]
        for _ in range(self.n_levels - 1):
            bands = [b.reduce(2) for b in bands]
            levels.append(np.asarray(Image.merge("RGBA", bands)))
        return levels

    def mosaic(self, x0: float, y0: float, x1: float, y1: float) -> Mosaic:
        """Texture covering at least ``[x0, x1] × [y0, y1]`` (map frame, metres), snapped to tiles."""
        t = self.tile_m
        key = (math.floor(x0 / t), math.floor(y0 / t), math.floor(x1 / t), math.floor(y1 / t))
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        tx0, ty0, tx1, ty1 = key
        rows = [[self.tile(tx, ty) for tx in range(tx0, tx1 + 1)] for ty in range(ty0, ty1 + 1)]
        levels = [
            np.concatenate([np.concatenate([p[lv] for p in row], axis=1) for row in rows], axis=0)
            for lv in range(self.n_levels)
        ]
        out = Mosaic(levels, tx0 * t, ty0 * t, self.texel_m)
        self._last = (key, out)
        return out
