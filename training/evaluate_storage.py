"""What a prior resolution costs (Table 7): stored MB per km² of mapped road, uplink MB per km driven.

+NMP replays the evaluation frames in time order at exact poses, as in Table 1.  Measured on the tiles it
builds, with the wire and storage codecs the service uses (``contract.wire``):

* **stored**: every tile as the store keeps it (float16, zstd), over the area of the cells the prior
  covers — the cost of mapping a km² of road;
* **uplink**: per traversal, the cells it changed in each tile it touched, as one 8-bit delta per tile
  (what the client's default policy sends: each cell about once per pass, docs/client.md), zstd-coded,
  over the km that traversal drove.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from nmp.contract import wire
from nmp.training.data import FrameRef, SimDataset
from nmp.training.evaluate import ModelSet, check_time_order, new_prior, prior_step
from nmp.training.features import FeatureCache
from nmp.training.progress import bar

__all__ = ["measure_storage"]


def measure_storage(
    models: ModelSet,
    dataset: SimDataset,
    cache: FeatureCache,
    refs: list[FrameRef],
    *,
    progress: bool = True,
    desc: str = "storage",
) -> dict[str, Any]:
    """Stored bytes per mapped km² and uplink bytes per km of +NMP's prior over ``refs`` (chronological)."""
    check_time_order(dataset, refs)
    prior = new_prior(models.nmp)
    step = prior_step(models.nmp, cache, prior, dataset.map_id)
    uplink = 0
    metres = 0.0
    before: dict = {}
    scene, last = None, None

    def send(now: dict) -> int:
        """Bytes of one pass's deltas: each changed tile's cells against the tile before the pass."""
        out = 0
        for key, tile in now.items():
            mask = wire.changed_cells(tile, before.get(key))
            if mask.any():
                out += len(wire.compress(wire.encode_delta(tile, mask, quantise=True)))
        return out

    with torch.inference_mode(), bar(total=len(refs), desc=desc, enabled=progress) as pb:
        for ref in refs:  # replay()'s order, with a look at the prior between traversals
            if ref.scene != scene:
                if scene is not None:  # the previous traversal is over: its uploads
                    uplink += send(prior.tiles(dataset.map_id))
                before = {k: t.copy() for k, t in prior.tiles(dataset.map_id).items()}
                scene, last = ref.scene, None
            step(ref)
            pose = cache.pose(ref)
            if last is not None:
                metres += math.hypot(pose.x - last.x, pose.y - last.y)
            last = pose
            pb.update(1)
        tiles = prior.tiles(dataset.map_id)
        uplink += send(tiles)
    stored = sum(len(wire.compress(wire.encode_tile(t))) for t in tiles.values())
    cell_m2 = prior.grid.resolution_m**2
    mapped = sum(int(np.any(t != 0, axis=0).sum()) for t in tiles.values()) * cell_m2 / 1e6  # km²
    km = metres / 1000
    return {
        "resolution_m": prior.grid.resolution_m,
        "tiles": len(tiles),
        "mapped_km2": round(mapped, 6),
        "km_driven": round(km, 3),
        "stored_mb": round(stored / 1e6, 3),
        "stored_mb_per_km2": round(stored / 1e6 / mapped, 2) if mapped else None,
        "uplink_mb": round(uplink / 1e6, 3),
        "uplink_mb_per_km": round(uplink / 1e6 / km, 3) if km else None,
    }
