"""The one geometry module: global prior grid, tiles, ego poses, BEV grid, and the warps between them.

Conventions (every part of the project uses these):

* Map frame: x east, y north, metres.  Global cell ``(i, j)`` covers
  ``y ∈ [i·r, (i+1)·r)`` and ``x ∈ [j·r, (j+1)·r)``; its centre is ``((j+½)·r, (i+½)·r)``.
* Tile ``(tx, ty)`` holds cells ``j ∈ [tx·T, (tx+1)·T)``, ``i ∈ [ty·T, (ty+1)·T)`` and is stored as a
  ``C × T × T`` array indexed ``[c, i - ty·T, j - tx·T]``.
* BEV grid: ego-aligned, rows ``u`` along ego *y* (ascending, row 0 at ``y_min``), columns ``v``
  along ego *x* (ascending, column 0 at ``x_min``).  A BEV feature map is ``C × H × W``.
* The prior lives on the ground plane, so poses are used as SE(2): ``(x, y, yaw)`` of ``ego2global``.

Read = bilinear sampling of the global prior at every BEV cell centre (zeros where nothing is
stored).  Write = for every global cell whose centre lies inside the BEV footprint, bilinear
sampling of the updated BEV features at that point (inverse warp: no holes), then replace.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

__all__ = [
    "BevSpec",
    "GridSpec",
    "Pose",
    "TileKey",
    "footprint_tiles",
    "read_prior",
    "tiles_in_bbox",
    "write_prior",
]


@dataclass(frozen=True, order=True)
class TileKey:
    """Global tile coordinates; negative values are valid."""

    tx: int
    ty: int

    def __str__(self) -> str:
        return f"({self.tx}, {self.ty})"


@dataclass(frozen=True)
class GridSpec:
    """The global prior grid of one map layer."""

    resolution_m: float = 0.3
    tile_cells: int = 128
    channels: int = 64

    def __post_init__(self) -> None:
        if not (self.resolution_m > 0 and math.isfinite(self.resolution_m)):
            raise ValueError(f"resolution_m must be a positive number, got {self.resolution_m}")
        if self.tile_cells < 1 or self.channels < 1:
            raise ValueError("tile_cells and channels must be positive")

    @property
    def tile_size_m(self) -> float:
        return self.resolution_m * self.tile_cells

    @property
    def tile_shape(self) -> tuple[int, int, int]:
        return (self.channels, self.tile_cells, self.tile_cells)

    @property
    def tile_nbytes(self) -> int:
        """Size of one float16 tile payload in bytes."""
        return self.channels * self.tile_cells * self.tile_cells * 2

    def empty_tile(self) -> np.ndarray:
        """The empty prior: a never-written tile is all zeros."""
        return np.zeros(self.tile_shape, dtype=np.float16)

    def tile_of_point(self, x: float, y: float) -> TileKey:
        return TileKey(math.floor(x / self.tile_size_m), math.floor(y / self.tile_size_m))


@dataclass(frozen=True)
class BevSpec:
    """The ego-aligned local BEV grid (default 60 m along x × 30 m along y at 0.3 m)."""

    x_range: tuple[float, float] = (-30.0, 30.0)
    y_range: tuple[float, float] = (-15.0, 15.0)
    resolution_m: float = 0.3

    @property
    def width(self) -> int:
        """Cells along ego x (columns)."""
        return round((self.x_range[1] - self.x_range[0]) / self.resolution_m)

    @property
    def height(self) -> int:
        """Cells along ego y (rows)."""
        return round((self.y_range[1] - self.y_range[0]) / self.resolution_m)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    def scaled(self, factor: int) -> BevSpec:
        """The same footprint at ``resolution / factor`` (e.g. the 0.15 m GT raster for ``factor=2``)."""
        return BevSpec(self.x_range, self.y_range, self.resolution_m / factor)

    def cell_centres(self) -> np.ndarray:
        """Ego-frame ``(x, y)`` of every cell centre, shape ``(H, W, 2)``, metres."""
        r = self.resolution_m
        xs = self.x_range[0] + (np.arange(self.width) + 0.5) * r
        ys = self.y_range[0] + (np.arange(self.height) + 0.5) * r
        gx, gy = np.meshgrid(xs, ys)  # (H, W) each
        return np.stack([gx, gy], axis=-1)

    def corners(self) -> np.ndarray:
        """Ego-frame corners of the footprint, shape ``(4, 2)``."""
        (x0, x1), (y0, y1) = self.x_range, self.y_range
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Pose:
    """An ``ego2global`` pose reduced to the ground plane: position ``(x, y)`` in metres, ``yaw`` in radians."""

    x: float
    y: float
    yaw: float

    @classmethod
    def from_matrix(cls, ego2global: np.ndarray | list) -> Pose:
        m = np.asarray(ego2global, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"ego2global must be 4x4, got shape {m.shape}")
        if not np.isfinite(m).all():
            raise ValueError("ego2global contains NaN or Inf")
        return cls(float(m[0, 3]), float(m[1, 3]), math.atan2(m[1, 0], m[0, 0]))

    def matrix(self) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        m = np.eye(4)
        m[:2, :2] = [[c, -s], [s, c]]
        m[:2, 3] = [self.x, self.y]
        return m

    def ego_to_global(self, pts: np.ndarray) -> np.ndarray:
        """``(..., 2)`` ego points → map-frame points."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        x, y = pts[..., 0], pts[..., 1]
        return np.stack([c * x - s * y + self.x, s * x + c * y + self.y], axis=-1)

    def global_to_ego(self, pts: np.ndarray) -> np.ndarray:
        """``(..., 2)`` map-frame points → ego points."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        dx, dy = pts[..., 0] - self.x, pts[..., 1] - self.y
        return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def tiles_in_bbox(grid: GridSpec, x0: float, y0: float, x1: float, y1: float) -> list[TileKey]:
    """Tiles that intersect the map-frame box ``[x0, x1] × [y0, y1]`` (metres)."""
    s = grid.tile_size_m
    txs = range(math.floor(x0 / s), math.floor(x1 / s) + 1)
    tys = range(math.floor(y0 / s), math.floor(y1 / s) + 1)
    return [TileKey(tx, ty) for ty in tys for tx in txs]


def footprint_tiles(pose: Pose, bev: BevSpec, grid: GridSpec, margin_m: float | None = None) -> list[TileKey]:
    """Tiles overlapping the BEV footprint at ``pose`` (plus ``margin_m``, default one cell, for bilinear reads)."""
    margin = grid.resolution_m if margin_m is None else margin_m
    corners = pose.ego_to_global(bev.corners())
    (x0, y0), (x1, y1) = corners.min(axis=0) - margin, corners.max(axis=0) + margin
    return tiles_in_bbox(grid, x0, y0, x1, y1)


def _gather(tiles: Mapping[TileKey, np.ndarray], grid: GridSpec, ii: np.ndarray, jj: np.ndarray) -> np.ndarray:
    """Values of global cells ``(ii, jj)`` (int arrays, shape ``(N,)``) → ``(C, N)`` float32; zeros if absent."""
    t = grid.tile_cells
    out = np.zeros((grid.channels, ii.size), dtype=np.float32)
    ty, tx = ii // t, jj // t
    for key, tile in tiles.items():
        if tile is None:
            continue
        sel = np.flatnonzero((tx == key.tx) & (ty == key.ty))
        if sel.size:
            out[:, sel] = tile[:, ii[sel] - key.ty * t, jj[sel] - key.tx * t]
    return out


def read_prior(tiles: Mapping[TileKey, np.ndarray | None], pose: Pose, bev: BevSpec, grid: GridSpec) -> np.ndarray:
    """Sample the global prior at every BEV cell centre.

    Args:
        tiles: ``C × T × T`` arrays of the tiles around the footprint (see :func:`footprint_tiles`);
            a missing key or ``None`` is the empty prior.
    Returns:
        ``C × H × W`` float32 local prior ``p_{t-1}``.
    """
    pts = pose.ego_to_global(bev.cell_centres()).reshape(-1, 2)
    fj = pts[:, 0] / grid.resolution_m - 0.5  # continuous cell coordinates, centres at integers
    fi = pts[:, 1] / grid.resolution_m - 0.5
    j0, i0 = np.floor(fj).astype(np.int64), np.floor(fi).astype(np.int64)
    wj, wi = (fj - j0).astype(np.float32), (fi - i0).astype(np.float32)
    out = (
        _gather(tiles, grid, i0, j0) * ((1 - wi) * (1 - wj))
        + _gather(tiles, grid, i0, j0 + 1) * ((1 - wi) * wj)
        + _gather(tiles, grid, i0 + 1, j0) * (wi * (1 - wj))
        + _gather(tiles, grid, i0 + 1, j0 + 1) * (wi * wj)
    )
    return out.reshape(grid.channels, bev.height, bev.width)


def write_prior(
    features: np.ndarray,
    pose: Pose,
    bev: BevSpec,
    grid: GridSpec,
    tiles: Mapping[TileKey, np.ndarray | None],
    keys: Iterable[TileKey] | None = None,
) -> dict[TileKey, np.ndarray]:
    """Write updated local features ``p_t`` back into the global tiles they cover.

    Args:
        features: ``C × H × W`` updated local prior.
        tiles: current tile contents (``None`` or missing = empty prior); they are not modified.
        keys: which tiles to write (default: every tile overlapping the footprint).
    Returns:
        New float16 ``C × T × T`` arrays for every written tile that the footprint touches.
    """
    if features.shape != (grid.channels, bev.height, bev.width):
        raise ValueError(f"features must be {(grid.channels, bev.height, bev.width)}, got {features.shape}")
    t, r = grid.tile_cells, grid.resolution_m
    feats = features.reshape(grid.channels, -1).astype(np.float32, copy=False)
    local = (np.arange(t) + 0.5) * r
    out: dict[TileKey, np.ndarray] = {}
    for key in footprint_tiles(pose, bev, grid, margin_m=0.0) if keys is None else keys:
        gx, gy = np.meshgrid(key.tx * t * r + local, key.ty * t * r + local)  # (T, T): rows i, cols j
        ego = pose.global_to_ego(np.stack([gx, gy], axis=-1)).reshape(-1, 2)
        inside = np.flatnonzero(
            (ego[:, 0] >= bev.x_range[0])
            & (ego[:, 0] < bev.x_range[1])
            & (ego[:, 1] >= bev.y_range[0])
            & (ego[:, 1] < bev.y_range[1])
        )
        if inside.size == 0:
            continue
        # Continuous BEV coordinates, clamped so edge cells replicate rather than fade to zero.
        fv = np.clip((ego[inside, 0] - bev.x_range[0]) / bev.resolution_m - 0.5, 0, bev.width - 1)
        fu = np.clip((ego[inside, 1] - bev.y_range[0]) / bev.resolution_m - 0.5, 0, bev.height - 1)
        v0 = np.minimum(np.floor(fv).astype(np.int64), bev.width - 2)
        u0 = np.minimum(np.floor(fu).astype(np.int64), bev.height - 2)
        wv, wu = (fv - v0).astype(np.float32), (fu - u0).astype(np.float32)
        w = bev.width
        sampled = (
            feats[:, u0 * w + v0] * ((1 - wu) * (1 - wv))
            + feats[:, u0 * w + v0 + 1] * ((1 - wu) * wv)
            + feats[:, (u0 + 1) * w + v0] * (wu * (1 - wv))
            + feats[:, (u0 + 1) * w + v0 + 1] * (wu * wv)
        )
        base = tiles.get(key)
        tile = grid.empty_tile() if base is None else np.array(base, dtype=np.float16, copy=True)
        flat = tile.reshape(grid.channels, -1)
        flat[:, inside] = sampled.astype(np.float16)
        out[key] = tile
    return out
