"""Fleet replay: many vehicles at once against one server, then the audit of the commit log (client/audit.py)."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx

from nmp.client.audit import audit_log
from nmp.client.inference import FrozenModel
from nmp.client.replay import FrameHook, ReplayOptions, public_summary, replay_scene
from nmp.client.tiles import TileClient
from nmp.contract.scene import LoadedScene


async def run_fleet(
    scenes: list[LoadedScene],
    vehicles: int,
    model: FrozenModel,
    base_url: str,
    *,
    out_dir: Path | None = None,
    pictures: bool = False,
    progress: bool = True,
    tile_cells: int = 128,
    token_for: Callable[[str], str] | None = None,
    on_frame: FrameHook | None = None,
    uploader_options: dict[str, Any] | None = None,
    drain_timeout_s: float = 30.0,
    transport: httpx.AsyncBaseTransport | None = None,
    cache_dir: Path | None = None,
) -> dict[str, Any]:
    """Vehicle ``i`` replays ``scenes[i % len(scenes)]`` as writer ``vehicle-i``; all run concurrently.

    The model weights are shared; one lock serialises inference (the CPU is the bottleneck
    anyway), while fetches, uploads and rebases of all vehicles interleave freely.
    ``token_for(writer)`` gives each vehicle (and the audit) its bearer token.  ``on_frame``,
    ``uploader_options`` and ``drain_timeout_s`` go to every vehicle's replay (tests pace the
    frames and shorten the flush interval with them); ``transport`` replaces httpx's own (tests
    watch the requests with it).  With ``cache_dir`` each vehicle keeps its tile cache on disk in
    ``cache_dir/<writer>`` between runs.

    The audit (``summary["audit"]``, ``audit_ok``) checks each map's log: chains without forks,
    bytes equal to the head commit, no acknowledged write lost, and every observation a vehicle
    saw committed in each tile it touched exactly once (``lost_observations``,
    ``duplicated_observations``).
    """
    compute_lock = asyncio.Lock()
    limits = httpx.Limits(max_connections=4 * vehicles, max_keepalive_connections=2 * vehicles)
    transport = transport or httpx.AsyncHTTPTransport(limits=limits)
    async with httpx.AsyncClient(base_url=base_url, timeout=60.0, transport=transport) as http:

        async def one(i: int) -> dict[str, Any]:
            options = ReplayOptions(
                out_dir=None if out_dir is None else out_dir / f"vehicle-{i:02d}",
                writer=f"vehicle-{i:02d}",
                token=None if token_for is None else token_for(f"vehicle-{i:02d}"),
                pictures=pictures,
                progress=progress,
                tile_cells=tile_cells,
                on_frame=on_frame,
                uploader=uploader_options,
                drain_timeout_s=drain_timeout_s,
                cache_dir=None if cache_dir is None else cache_dir / f"vehicle-{i:02d}",
            )
            return await replay_scene(scenes[i % len(scenes)], model, http, options, compute_lock=compute_lock)

        per_vehicle = await asyncio.gather(*(one(i) for i in range(vehicles)))
        maps = {s.scene.map_id for s in scenes}
        audits = {}
        for map_id in sorted(maps):
            acked = [e for v in per_vehicle if v["map_id"] == map_id for e in v["acked_etags"]]
            observed = [v["acked_observations"] for v in per_vehicle if v["map_id"] == map_id]
            audits[map_id] = await audit_log(
                TileClient(
                    http,
                    map_id,
                    model.grid(tile_cells),
                    model_id=model.model_id,
                    token=None if token_for is None else token_for("fleet-audit"),
                ),
                acked,
                observed,
            )

    def total(key: str) -> int:
        return sum(v[key] for v in per_vehicle)

    summary = {
        "vehicles": vehicles,
        "scenes": [s.scene.scene_id for s in scenes],
        "weights": per_vehicle[0]["weights"],
        "frames": total("frames"),
        "conflicts": total("conflicts"),
        "rebases": total("rebases"),
        "tiles_written": sum(v["tiles"]["written"] for v in per_vehicle),
        "tiles_read": sum(v["tiles"]["read"] for v in per_vehicle),
        "tiles_not_modified": sum(v["tiles"]["not_modified"] for v in per_vehicle),
        "bytes": {
            "down": sum(v["bytes"]["down"] for v in per_vehicle),
            "up": sum(v["bytes"]["up"] for v in per_vehicle),
        },
        "all_uploads_committed": all(v["all_uploads_committed"] for v in per_vehicle),
        "lost_updates": sum(a.lost_updates for a in audits.values()),
        "lost_observations": sum(a.lost_observations for a in audits.values()),
        "duplicated_observations": sum(a.duplicated_observations for a in audits.values()),
        "lost_answers_found_in_log": sum(v["uploads"]["found_in_log"] for v in per_vehicle),
        "audit": {m: a.model_dump() for m, a in audits.items()},
        "audit_ok": all(a.ok for a in audits.values()),
        "per_vehicle": [public_summary(v) for v in per_vehicle],
    }
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "fleet_summary.json").write_text(json.dumps(summary, indent=2))
    return summary
