"""Bytes per km a car sends and receives, the full-tile path against the delta path.

    python benchmarks/bandwidth.py [--worlds procedural berlin] [--km 2.0] [--settings full delta8]
                                   [--fleet 4] [--fleet-km 0.6] [--cache .nmp/bench/bandwidth]

Per world (a procedural city and the Berlin import, ``benchmarks/bandwidth_scenes.py``; rendered
once and cached) and per upload setting, a fresh embedded tile server (loopback) and the shipped
model (``model/checkpoints``, the client's normal loading): the drive twice (the second reads what
the first wrote), then a fleet of ``--fleet`` vehicles on overlapping stretches of the procedural
drive, all at once.  For each it prints MB/km up and down (HTTP bodies on the wire), requests/km,
the staleness of a committed observation (drive time from its frame to the commit of the last tile
it touched; the replay runs faster than real time, so this is what the upload policy holds, not
network latency), 412s and rebases, and mIoU; the second drive's mIoU is compared with today's
path.  Then the uplink split by request kind, and the 8-bit quantisation error measured on the
features the first drive stored.

Settings (``client.uploader.UploadPolicy``):
  full     today's path (FULL_TILES): every dirty tile, whole float16, every 2 s (wall clock)
  delta16  held until the car leaves the tile (or 10 s of drive time), changed cells only, float16, zstd
  delta8   the same with 8-bit values per channel (scale/offset)

Targets (second drive): up <= 8 MB/km, down <= 15 MB/km, mIoU within 0.5 of ``full``, staleness p95 <= 15 s;
the exit status is 1 when the default uplink (``delta8``) misses one.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bandwidth_scenes import DEFAULT_CACHE, WORLDS, ensure_scene  # noqa: E402

from nmp.client.embedded import EmbeddedServer  # noqa: E402
from nmp.client.fleet import run_fleet  # noqa: E402
from nmp.client.inference import FrozenModel, load_frozen_model  # noqa: E402
from nmp.client.replay import ReplayOptions, distance_km, replay_scene  # noqa: E402
from nmp.client.tiles import TileClient  # noqa: E402
from nmp.client.uploader import FULL_TILES, UploadPolicy  # noqa: E402
from nmp.contract import wire  # noqa: E402
from nmp.contract.geometry import TileKey  # noqa: E402
from nmp.contract.scene import LoadedScene, load_scene  # noqa: E402
from nmp.contract.wire import UPLINK_BUDGET_MB_PER_KM  # noqa: E402

SETTINGS = {
    "full": FULL_TILES,
    "delta16": UploadPolicy(quantise=False),  # lossless deltas
    "delta8": UploadPolicy(),  # the default: 8-bit deltas
}
DEFAULT = "delta8"  # what `nmp-client` sends unless told otherwise (--uplink)
TARGET_UP, TARGET_DOWN, TARGET_MIOU, TARGET_STALE = UPLINK_BUDGET_MB_PER_KM, 15.0, 0.5, 15.0
MB = 1e6


def first_km(loaded: LoadedScene, km: float, start: int = 0, tag: str = "") -> LoadedScene:
    """The frames of ``loaded`` from ``start`` until ``km`` are driven."""
    frames = loaded.scene.frames[start:]
    poses = [f.pose() for f in frames]
    d, end = 0.0, len(frames)
    for k in range(1, len(frames)):
        d += float(np.hypot(poses[k].x - poses[k - 1].x, poses[k].y - poses[k - 1].y))
        if d >= km * 1000:
            end = k + 1
            break
    scene = loaded.scene.model_copy(update={"frames": frames[:end], "scene_id": loaded.scene.scene_id + tag})
    return LoadedScene(scene=scene, root=loaded.root)


def row(summary: dict[str, Any]) -> dict[str, Any]:
    km = summary["km_driven"]
    return {
        "km": km,
        "up": summary["bytes"]["up"] / MB / km,
        "down": summary["bytes"]["down"] / MB / km,
        "req": summary["requests"] / km,
        "stale50": summary["staleness_s"].get("p50", float("nan")),
        "stale95": summary["staleness_s"].get("p95", float("nan")),
        "conflicts": summary["conflicts"],
        "rebases": summary["rebases"],
        "miou": summary.get("metrics", {}).get("miou", float("nan")),  # percent
        "by_kind": summary["bytes"]["by_kind"],
        "committed": summary["all_uploads_committed"],
    }


async def drive_twice(loaded: LoadedScene, model: FrozenModel, server: EmbeddedServer, policy: UploadPolicy) -> list:
    out = []
    async with httpx.AsyncClient(base_url=server.url, timeout=120.0) as http:
        for k in (1, 2):
            options = ReplayOptions(
                writer=f"car-{k}", token=server.token(f"car-{k}"), pictures=False, progress=False,
                uploader={"policy": policy}, drain_timeout_s=120.0,
            )  # fmt: skip
            out.append(await replay_scene(loaded, model, http, options))
    return out


async def quantisation_error(server: EmbeddedServer, map_id: str, model: FrozenModel) -> dict[str, float]:
    """8-bit deltas of every stored tile's written cells: the worst error, against half a step and the spread."""
    async with httpx.AsyncClient(base_url=server.url, timeout=120.0) as http:
        client = TileClient(http, map_id, model.grid(), token=server.token("audit", "read"))
        worst_abs, worst_ratio, spread = 0.0, 0.0, []
        for entry in await client.listing():
            raw, _ = await client.get_bytes(TileKey(entry.tx, entry.ty))
            tile = wire.decode_tile(raw, client.grid)
            mask = wire.changed_cells(tile, None)
            back = wire.apply_delta(
                None, wire.decode_delta(wire.encode_delta(tile, mask, quantise=True), client.grid), client.grid
            )
            v, q = tile[:, mask].astype(np.float32), back[:, mask].astype(np.float32)
            err = np.abs(q - v).max(axis=1)
            half_step = (v.max(axis=1) - v.min(axis=1)) / 255 / 2
            worst_abs = max(worst_abs, float(err.max()))
            worst_ratio = max(worst_ratio, float((err / np.maximum(half_step, 1e-12)).max()))
            spread.append(float(v.std()))
    return {"max_abs": worst_abs, "max_over_half_step": worst_ratio, "feature_std": float(np.mean(spread))}


def fleet_scenes(loaded: LoadedScene, vehicles: int, km: float) -> list[LoadedScene]:
    """Vehicle ``i`` drives ``km`` from frame ``i·step`` of the drive: neighbours share most of their route."""
    n = len(first_km(loaded, km).scene.frames)
    step = max(1, n // 4)
    return [first_km(loaded, km, start=i * step, tag=f"-v{i}") for i in range(vehicles)]


def fleet_row(summary: dict[str, Any]) -> dict[str, Any]:
    per = summary["per_vehicle"]
    km = sum(v["km_driven"] for v in per)
    mious = [v["metrics"]["miou"] for v in per if "metrics" in v]
    return {
        "km": km,
        "up": summary["bytes"]["up"] / MB / km,
        "down": summary["bytes"]["down"] / MB / km,
        "req": sum(v["requests"] for v in per) / km,
        "stale50": float(np.median([v["staleness_s"].get("p50", np.nan) for v in per])),
        "stale95": float(np.max([v["staleness_s"].get("p95", np.nan) for v in per])),
        "conflicts": summary["conflicts"],
        "rebases": summary["rebases"],
        "miou": float(np.mean(mious)) if mious else float("nan"),
        "audit_ok": summary["audit_ok"],
        "committed": summary["all_uploads_committed"],
    }


HEAD = (
    f"{'run':<28}{'km':>6}{'up MB/km':>10}{'down MB/km':>11}{'req/km':>8}{'stale p50/p95 s':>17}{'412/rebase':>12}"
    f"{'mIoU':>7}"
)


def line(name: str, r: dict[str, Any]) -> str:
    stale = f"{r['stale50']:.1f}/{r['stale95']:.1f}"
    extra = "" if r.get("committed", True) else "  NOT ALL COMMITTED"
    if "audit_ok" in r:
        extra += "  audit ok" if r["audit_ok"] else "  AUDIT FAILED"
    return (
        f"{name:<28}{r['km']:>6.2f}{r['up']:>10.2f}{r['down']:>11.2f}{r['req']:>8.1f}{stale:>17}"
        f"{r['conflicts']:>6}/{r['rebases']:<5}{r['miou']:>7.2f}{extra}"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--worlds", nargs="+", choices=WORLDS, default=list(WORLDS))
    parser.add_argument("--km", type=float, default=2.0, help="length of the drive (of the cached 2 km scenes)")
    parser.add_argument("--settings", nargs="+", choices=list(SETTINGS), default=["full", "delta16", "delta8"])
    parser.add_argument("--fleet", type=int, default=4, help="vehicles of the fleet run (0: none)")
    parser.add_argument("--fleet-km", type=float, default=0.6, help="how far each fleet vehicle drives")
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE)
    args = parser.parse_args()

    model = load_frozen_model()
    print(f"model: {model.description} (trained={model.trained}), grid {model.grid()}")
    results: dict[tuple[str, str], dict[str, Any]] = {}
    qerr: dict[str, dict[str, float]] = {}
    started = time.perf_counter()
    for world in args.worlds:
        loaded = first_km(load_scene(ensure_scene(args.cache, world, max(2.0, args.km))), args.km)
        print(f"\n{world}: {len(loaded.scene.frames)} frames, {distance_km(loaded):.2f} km\n{HEAD}", flush=True)
        for name in args.settings:
            t0 = time.perf_counter()
            with tempfile.TemporaryDirectory(prefix="nmp-bw-") as tmp:
                server = EmbeddedServer(Path(tmp) / "store", log_path=Path(tmp) / "server.log")
                with server:
                    drives = asyncio.run(drive_twice(loaded, model, server, SETTINGS[name]))
                    if name == "full":
                        qerr[world] = asyncio.run(quantisation_error(server, loaded.scene.map_id, model))
            for k, s in enumerate(drives, 1):
                results[(world, f"{name} drive {k}")] = row(s)
                print(line(f"  {name} drive {k}", results[(world, f"{name} drive {k}")]), flush=True)
            print(f"  {name}: {time.perf_counter() - t0:.0f} s", flush=True)
        if args.fleet and world == args.worlds[0]:
            scenes = fleet_scenes(loaded, args.fleet, args.fleet_km)
            for name in args.settings:
                t0 = time.perf_counter()
                with tempfile.TemporaryDirectory(prefix="nmp-bw-") as tmp:
                    server = EmbeddedServer(Path(tmp) / "store", log_path=Path(tmp) / "server.log")
                    with server:
                        summary = asyncio.run(
                            run_fleet(
                                scenes,
                                args.fleet,
                                model,
                                server.url,
                                progress=False,
                                token_for=server.token,
                                uploader_options={"policy": SETTINGS[name]},
                                drain_timeout_s=120.0,
                            )  # fmt: skip
                        )
                results[(world, f"{name} fleet x{args.fleet}")] = fleet_row(summary)
                print(line(f"  {name} fleet x{args.fleet}", results[(world, f"{name} fleet x{args.fleet}")]))
                print(f"  fleet {name}: {time.perf_counter() - t0:.0f} s", flush=True)

    print(f"\n{HEAD}")
    for world in args.worlds:
        print(world)
        for (w, name), r in results.items():
            if w == world:
                print(line("  " + name, r))
    print("\nuplink by request kind, second drive (MB/km: write / read / commits / map):")
    for (w, name), r in results.items():
        if name.endswith("drive 2"):
            kinds = r["by_kind"]
            parts = " / ".join(
                f"{kinds.get(k, {}).get('up', 0) / MB / r['km']:.3f}" for k in ("write", "read", "commits", "map")
            )
            down = " / ".join(
                f"{kinds.get(k, {}).get('down', 0) / MB / r['km']:.3f}" for k in ("write", "read", "commits", "map")
            )
            print(f"  {w:<11}{name:<18} up {parts}   down {down}")
    for world, q in qerr.items():
        print(
            f"\n8-bit error on {world}'s stored features: max |error| {q['max_abs']:.4f} "
            f"({q['max_over_half_step']:.2f} x half a quantisation step; feature std {q['feature_std']:.3f})"
        )

    print("\ntargets on the second drive (up <= 8, down <= 15 MB/km, mIoU within 0.5 of full, staleness p95 <= 15 s):")
    ok = True
    for world in args.worlds:
        ref = results.get((world, "full drive 2"))
        for name in args.settings:
            r = results.get((world, f"{name} drive 2"))
            if r is None or name == "full":
                continue
            checks: dict[str, bool | None] = {
                "up": r["up"] <= TARGET_UP,
                "down": r["down"] <= TARGET_DOWN,
                # against full tiles on the same drive; without a full run there is nothing to hold it to
                "mIoU": abs(r["miou"] - ref["miou"]) <= TARGET_MIOU if ref else None,
                "staleness": r["stale95"] <= TARGET_STALE,
            }
            if name == DEFAULT:  # the exit status is the default uplink's; the others are shown for comparison
                ok &= all(v is not False for v in checks.values())
            verdict = ", ".join(
                f"{k} {'not measured (no full run)' if v is None else 'met' if v else 'MISSED'}"
                for k, v in checks.items()
            )
            head = (
                f"up {ref['up'] / r['up']:.0f}x less than full, mIoU {r['miou'] - ref['miou']:+.2f}"
                if ref
                else f"up {r['up']:.2f} MB/km"
            )
            print(f"  {world:<11}{name:<8} {head}: {verdict}")
    print(f"\ntotal {time.perf_counter() - started:.0f} s")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
