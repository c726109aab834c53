"""How good is the fleet's map: the exported global map scored against the world's GT, by number of drives.

    python benchmarks/global_map.py out/data/pilot-city --areas test --name procedural-city
    python benchmarks/global_map.py out/data/pilot-berlin --areas all --name berlin

For each pass ``k`` (traversal ``k`` of every chosen area, driven in order through one embedded tile
server with the shipped model), the map layer is exported (``client/export.py``, incremental) and each
decoded tile is scored against the world's GT raster of the same cells (``maps/gt.py``, the HDMapNet
protocol of the per-frame tables: 0.15 m, 5 px lines, filled crossings) over the cells the fleet has
observed (non-empty prior).  Beside it, the per-frame mIoU of the same pass (what the cars decoded live).
Writes ``results/global-map/<name>.json`` and ``.md`` with the commit and the configuration.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from nmp.client.embedded import EmbeddedServer
from nmp.client.export import ExportOptions, export_map, load_probabilities
from nmp.client.inference import load_frozen_model
from nmp.client.replay import ON_THRESHOLD, ReplayOptions, replay_scene
from nmp.client.tiles import TileClient
from nmp.contract.geometry import BevSpec, Pose, TileKey
from nmp.contract.scene import CLASSES, load_scene
from nmp.evaluation import IoUAccumulator
from nmp.maps.gt import GtRasterizer
from nmp.maps.world import World

REPO = Path(__file__).resolve().parents[1]


def scenes_by_pass(dataset: Path, areas: str) -> list[list[Path]]:
    """``[pass k] → scene.json of traversal k of each area`` (``areas``: test, train or all)."""
    splits = json.loads((dataset / "splits.json").read_text())
    geo = splits.get("geography", {})
    names = sorted({p.name.split("-")[0] for p in (dataset / "scenes").iterdir()})
    chosen = names if areas == "all" else geo.get(f"{areas}_areas", names)
    folders = sorted(p for p in (dataset / "scenes").iterdir() if p.name.split("-")[0] in chosen)
    passes: dict[str, list[Path]] = {}
    for f in folders:
        passes.setdefault(f.name.split("-")[1], []).append(f / "scene.json")
    return [passes[k] for k in sorted(passes)]


def score_export(out: Path, world: World, manifest: dict) -> dict:
    """Per-class IoU (%) of the exported map against the GT over the observed cells, and the observed area."""
    gt_of = GtRasterizer(world)
    r, st = manifest["resolution_m"], manifest["tile_cells"]
    half = st * r / 2
    bev = BevSpec((-half, half), (-half, half), r)
    acc = IoUAccumulator()
    observed_cells = 0
    for t in manifest["tiles"]:
        key = TileKey(t["tx"], t["ty"])
        probs = load_probabilities(out, key)
        seen = ~np.isnan(probs).all(axis=0)
        if not seen.any():
            continue
        # yaw 0: the BEV rows are map y ascending and the columns map x, as a tile's cells are
        gt = gt_of(Pose((key.tx + 0.5) * st * r, (key.ty + 0.5) * st * r, 0.0), bev)
        acc.add((np.nan_to_num(probs) > ON_THRESHOLD) & seen, gt & seen)
        observed_cells += int(seen.sum())
    return {**acc.summary(), "observed_km2": round(observed_cells * r * r / 1e6, 4)}


def per_frame(summaries: list[dict]) -> dict:
    """The pass's per-frame IoU: each scene's, weighted by its frames."""
    rows = [s["metrics"] for s in summaries if "metrics" in s]
    frames = sum(m["frames"] for m in rows)
    out = {f"iou_{c}": sum(m[f"iou_{c}"] * m["frames"] for m in rows) / frames for c in CLASSES}
    return {**out, "miou": sum(m["miou"] * m["frames"] for m in rows) / frames, "frames": frames}


_SERVER: EmbeddedServer | None = None


def _token(url: str, writer: str = "map-export") -> str:
    assert _SERVER is not None
    return _SERVER.token(writer, "write")


def table(record: dict) -> str:
    lines = [
        f"# The fleet's map against the GT: {record['name']}",
        "",
        f"Dataset `{record['dataset']}` (world `{record['world']}`), areas `{record['areas']}`; the shipped model "
        f"`{record['model']}`; commit `{record['commit']}`; {record['date']}. Command: `{record['command']}`.",
        "",
        "IoU (%) on the 0.15 m GT raster (HDMapNet protocol) over the cells the fleet observed. *Global*: the "
        "exported map (`nmp-client export-map`, the prior of all drives so far decoded tile by tile). *Per-frame*: "
        "what the cars decoded live during that pass (frame-weighted over its scenes).",
        "",
        "| pass | drives | observed km² | global divider | crossing | boundary | **global mIoU** | per-frame mIoU |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in record["rows"]:
        g, f = r["global"], r["per_frame"]
        lines.append(
            f"| {r['pass']} | {r['drives']} | {g['observed_km2']:.3f} | {g['iou_divider']:.1f} | "
            f"{g['iou_crossing']:.1f} | {g['iou_boundary']:.1f} | **{g['miou']:.1f}** | {f['miou']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def plot(folder: Path) -> Path:
    """``global-map.png``: global and per-frame mIoU against drives, one colour per world (each record in folder)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 3.8))
    for k, path in enumerate(sorted(folder.glob("*.json"))):
        record = json.loads(path.read_text())
        drives = [r["drives"] for r in record["rows"]]
        ax.plot(
            drives,
            [r["global"]["miou"] for r in record["rows"]],
            "-o",
            color=f"C{k}",
            label=f"{record['name']}: global map",
        )
        ax.plot(
            drives,
            [r["per_frame"]["miou"] for r in record["rows"]],
            "--",
            marker="x",
            color=f"C{k}",
            label=f"{record['name']}: per-frame",
        )
    ax.set_xlabel("drives that built the map")
    ax.set_ylabel("mIoU (%) over the observed cells")
    ax.set_title("The fleet's map against the GT")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = folder / "global-map.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    global _SERVER
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path, help="an nmp-sim dataset folder (scenes/, splits.json, world.json)")
    p.add_argument("--areas", choices=["test", "train", "all"], default="test")
    p.add_argument("--name", required=True, help="results/global-map/<name>.md")
    p.add_argument("--passes", type=int, default=99, help="at most this many passes")
    p.add_argument("--checkpoint", type=Path)
    p.add_argument("--out", type=Path, default=REPO / "results" / "global-map")
    p.add_argument("--work", type=Path, help="keep the store and the export here (default: a temporary folder)")
    args = p.parse_args(argv)
    passes = scenes_by_pass(args.dataset, args.areas)
    world = World.load(args.dataset / "world.json")
    made_by = (
        json.loads((args.dataset / "made_by.json").read_text()) if (args.dataset / "made_by.json").is_file() else {}
    )
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        store = work / "store"
        store.mkdir(parents=True, exist_ok=True)
        _SERVER = EmbeddedServer(store, log_path=work / "server.log")
        with _SERVER as url:
            model = load_frozen_model(args.checkpoint)
            rows = asyncio.run(_run(url, args, passes, world, work / "export", model))
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=REPO).stdout.strip()
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "--", "client", "maps", "model", "benchmarks"],
        capture_output=True,
        text=True,
        cwd=REPO,
    ).stdout.strip()
    record = {
        "name": args.name,
        "dataset": str(args.dataset),
        "world": made_by.get("generate", {}).get("world", world.map_id),
        # made_by.json where the lab pipeline made the dataset, else the config nmp-sim wrote into its manifest
        "dataset_config": made_by.get("generate") or json.loads((args.dataset / "manifest.json").read_text())["config"],
        "areas": args.areas,
        "model": model.model_id,
        "commit": commit + ("+dirty" if dirty else ""),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "command": "python benchmarks/global_map.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "threshold": ON_THRESHOLD,
        "rows": rows,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.name}.json").write_text(json.dumps(record, indent=1))
    (args.out / f"{args.name}.md").write_text(table(record))
    print(table(record))
    print(plot(args.out))
    return 0


async def _run(url: str, args, passes, world: World, export_dir: Path, model) -> list[dict]:
    rows = []
    async with httpx.AsyncClient(base_url=url, timeout=120.0) as http:
        for k, scenes in enumerate(passes[: args.passes], start=1):
            t0 = time.monotonic()
            summaries = []
            for path in scenes:
                loaded = load_scene(path)
                writer = f"vehicle-{k:02d}"
                options = ReplayOptions(writer=writer, token=_token(url, writer), pictures=False, progress=False)
                summaries.append(await replay_scene(loaded, model, http, options))
            client = TileClient(
                http, loaded.scene.map_id, model.grid(), writer="map-export", model_id=model.model_id, token=_token(url)
            )
            report = await export_map(client, model, ExportOptions(out=export_dir, png_levels=0))
            manifest = json.loads((export_dir / "manifest.json").read_text())
            row = {
                "pass": k,
                "drives": sum(len(p) for p in passes[:k]),
                "tiles": report.tiles,
                "decoded": report.decoded,
                "global": score_export(export_dir, world, manifest),
                "per_frame": per_frame(summaries),
                "elements": report.elements,
                "seconds": round(time.monotonic() - t0, 1),
            }
            print(json.dumps(row), flush=True)
            rows.append(row)
    return rows


if __name__ == "__main__":
    sys.exit(main())
