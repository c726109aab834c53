"""An in-memory global neural map prior for training and evaluation: sparse float16 tiles per map.

It uses the contract's geometry (:func:`contract.geometry.read_prior` / :func:`write_prior`
over :func:`footprint_tiles`) and the same float16 tile format as the tile server, so what the
fusion learns to read is exactly what a vehicle reads from the server.
"""

from __future__ import annotations

import numpy as np

from nmp.contract.geometry import BevSpec, GridSpec, Pose, TileKey, footprint_tiles, read_prior, write_prior

__all__ = ["GlobalPrior"]


class GlobalPrior:
    """``(map_id, TileKey) → C×T×T`` float16 tiles; a tile never written is the empty prior (zeros)."""

    def __init__(self, grid: GridSpec, bev: BevSpec) -> None:
        self.grid = grid
        self.bev = bev
        self._tiles: dict[tuple[str, TileKey], np.ndarray] = {}

    def reset(self) -> None:
        """Forget everything: the empty prior (start of every epoch and of every evaluation)."""
        self._tiles.clear()

    def __len__(self) -> int:
        return len(self._tiles)

    def _view(self, map_id: str, keys: list[TileKey]) -> dict[TileKey, np.ndarray]:
        return {k: t for k in keys if (t := self._tiles.get((map_id, k))) is not None}

    def read(self, map_id: str, pose: Pose) -> np.ndarray:
        """The local prior ``p_{t-1}`` at ``pose``: ``C×H×W`` float32 (zeros where nothing is stored)."""
        keys = footprint_tiles(pose, self.bev, self.grid)
        return read_prior(self._view(map_id, keys), pose, self.bev, self.grid)

    def write(self, map_id: str, pose: Pose, features: np.ndarray) -> None:
        """Replace the global cells under the footprint at ``pose`` with ``features`` (``C×H×W``, ``p_t``)."""
        keys = footprint_tiles(pose, self.bev, self.grid, margin_m=0.0)
        for key, tile in write_prior(features, pose, self.bev, self.grid, self._view(map_id, keys), keys).items():
            self._tiles[(map_id, key)] = tile

    def tiles(self, map_id: str) -> dict[TileKey, np.ndarray]:
        """The tiles written so far on ``map_id`` (the arrays themselves: copy before changing the prior)."""
        return {k: t for (m, k), t in self._tiles.items() if m == map_id}

    @property
    def nbytes(self) -> int:
        return sum(t.nbytes for t in self._tiles.values())
