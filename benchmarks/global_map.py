"""How good is the fleet's map: the exported global map scored against the world's GT, by number of drives.

    python benchmarks/global_map.py out/data/pilot-city --areas test --name procedural-city
    python benchmarks/global_map.py out/data/pilot-berlin --areas all --name berlin

For each pass ``k`` (traversal ``k`` of every chosen area, driven in order through one embedded tile
server with the shipped model), the map layer is exported (``client/export.py``, incremental) and each
decoded tile is scored against the world's GT raster of the same cells (``maps/gt.py``, the HDMapNet
protocol of the per-frame tables: 0.15 m, 5 px lines, filled crossings) over the cells the fleet has
observed (non-empty prior); and the export's own vectors (``map.geojson``, the whole map one set) against the
world's map elements cut to the observed cells, by Chamfer-distance AP at 0.5 / 1.0 / 1.5 m
(``evaluation/vector_ap.py``, the protocol of the per-frame Table 2).  Beside it, the per-frame mIoU and AP of
the same pass (what the cars decoded live, scored at the frame's true pose).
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
import shapely
import shapely.affinity
from shapely.geometry import LineString, Polygon, box

from nmp.client.embedded import EmbeddedServer
from nmp.client.export import ExportOptions, export_map, load_probabilities
from nmp.client.inference import load_frozen_model
from nmp.client.replay import ON_THRESHOLD, ReplayOptions, replay_scene
from nmp.client.tiles import TileClient
from nmp.contract.geometry import BevSpec, Pose, TileKey
from nmp.contract.scene import CLASSES, load_scene
from nmp.evaluation import IoUAccumulator
from nmp.evaluation.vector_ap import VectorAPAccumulator
from nmp.maps.gt import GtRasterizer
from nmp.maps.vector_gt import VectorGt
from nmp.maps.vectors import MapElement, from_geojson, read_geojson
from nmp.maps.world import GeoReference, World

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


def observed_region(seen: np.ndarray, bev: BevSpec) -> Polygon:
    """The cells of ``seen`` (``H × W`` bool on ``bev``) as one (multi)polygon in ``bev``'s frame, metres."""
    r, (x0, y0) = bev.resolution_m, (bev.x_range[0], bev.y_range[0])
    boxes = []
    for row in np.flatnonzero(seen.any(axis=1)):
        edges = np.flatnonzero(np.diff(np.concatenate([[0], seen[row].astype(np.int8), [0]])))
        for c0, c1 in zip(edges[::2], edges[1::2]):  # runs of seen cells [c0, c1)
            boxes.append(box(x0 + c0 * r, y0 + row * r, x0 + c1 * r, y0 + (row + 1) * r))
    return shapely.unary_union(boxes)


def clip_elements(
    elements: list[MapElement], region, *, min_length_m: float = 1.0, min_area_m2: float = 1.0
) -> list[MapElement]:
    """The parts of ``elements`` inside ``region``, as instances (VectorGt's noise filter on the pieces)."""
    out = []
    for el in elements:
        for g in shapely.get_parts(el.geometry.intersection(region)):
            if el.label == "crossing" and isinstance(g, Polygon) and g.area >= min_area_m2:
                out.append(MapElement(el.label, Polygon(g.exterior), el.score))
            elif el.label != "crossing" and isinstance(g, LineString) and g.length >= min_length_m:
                out.append(MapElement(el.label, g, el.score))
    return out


def score_export(out: Path, world: World, manifest: dict, window_m: tuple[float, float] = (60.0, 30.0)) -> dict:
    """The exported map against the GT over the observed cells: IoU (%) per class, vector AP, the observed area.

    IoU tile by tile on the decoded rasters.  AP on the exported vectors themselves (``map.geojson``) against the
    world's map elements cut to the observed cells: in map-aligned windows of ``window_m`` (the per-frame BEV's
    size; both sides cut to each window, each window a "frame", so an instance is as long as in the per-frame
    tables), and the whole map as one set (``whole_*``: a road's line is then one instance end to end).
    """
    gt_of = GtRasterizer(world)
    r, st = manifest["resolution_m"], manifest["tile_cells"]
    half = st * r / 2
    bev = BevSpec((-half, half), (-half, half), r)
    acc = IoUAccumulator()
    observed_cells, region = 0, []
    for t in manifest["tiles"]:
        key = TileKey(t["tx"], t["ty"])
        probs = load_probabilities(out, key)
        seen = ~np.isnan(probs).all(axis=0)
        if not seen.any():
            continue
        # yaw 0: the BEV rows are map y ascending and the columns map x, as a tile's cells are
        centre = Pose((key.tx + 0.5) * st * r, (key.ty + 0.5) * st * r, 0.0)
        gt = gt_of(centre, bev)
        acc.add((np.nan_to_num(probs) > ON_THRESHOLD) & seen, gt & seen)
        region.append(shapely.affinity.translate(observed_region(seen, bev), centre.x, centre.y))
        observed_cells += int(seen.sum())
    whole, windowed = VectorAPAccumulator(), VectorAPAccumulator()
    if region:
        observed = shapely.unary_union(region)
        x0, y0, x1, y1 = observed.bounds
        everywhere = BevSpec((x0, x1), (y0, y1), r)  # the map frame itself (pose 0), cut to the observed cells
        predicted = exported_elements(out)
        truth = clip_elements(VectorGt(world)(Pose(0.0, 0.0, 0.0), everywhere), observed)
        whole.add(predicted, truth)
        add_windows(windowed, predicted, truth, observed, window_m)
    return {
        **acc.summary(),
        **_ap_summary(windowed),
        **{f"whole_{k}": v for k, v in _ap_summary(whole).items()},
        "window_m": list(window_m),
        "observed_km2": round(observed_cells * r * r / 1e6, 4),
    }


def add_windows(
    acc: VectorAPAccumulator,
    predicted: list[MapElement],
    truth: list[MapElement],
    observed,
    size_m: tuple[float, float],
) -> None:
    """Both sides cut into the ``size_m`` windows over ``observed`` (the GT to the observed part), one frame each."""
    for window in windows(observed, size_m):
        acc.add(clip_elements(predicted, window), clip_elements(truth, window.intersection(observed)))


def windows(region, size_m: tuple[float, float]) -> list[Polygon]:
    """Axis-aligned ``size_m`` (x, y) windows on a grid over ``region``'s bounds, those that overlap it."""
    x0, y0, x1, y1 = region.bounds
    wx, wy = size_m
    out = []
    for gx in np.arange(np.floor(x0 / wx) * wx, x1, wx):
        for gy in np.arange(np.floor(y0 / wy) * wy, y1, wy):
            cell = box(gx, gy, gx + wx, gy + wy)
            if cell.intersects(region) and cell.intersection(region).area > 0:
                out.append(cell)
    return out


def _window(bev: BevSpec) -> tuple[float, float]:
    """The per-frame BEV's extent (x, y), metres: the size of the windows the global map's AP is taken in."""
    return (bev.x_range[1] - bev.x_range[0], bev.y_range[1] - bev.y_range[0])


def exported_elements(out: Path) -> list[MapElement]:
    """The export's ``map.geojson`` as map-frame elements (WGS84 coordinates taken back through its georef)."""
    doc = json.loads((out / "map.geojson").read_text())
    elements = from_geojson(doc)
    if doc.get("reference_frame") != "WGS84":
        return elements
    georef = GeoReference(doc["georef"]["proj"], tuple(doc["georef"]["origin_m"]))
    return [el.transformed(georef.from_lonlat) for el in elements]


def _ap_summary(ap: VectorAPAccumulator) -> dict:
    """The AP figures kept in a row: per class (mean over thresholds), mAP, and the instance counts."""
    s = ap.summary()
    keep = [f"ap_{c}" for c in CLASSES] + ["map"] + [f"gt_{c}" for c in CLASSES] + [f"pred_{c}" for c in CLASSES]
    return {k: None if s[k] != s[k] else s[k] for k in keep}  # NaN (a class with no GT instance) → null


def add_per_frame(
    acc: VectorAPAccumulator, scene_path: Path, vectors_dir: Path, world_vectors: VectorGt, bev: BevSpec
) -> None:
    """Add one replayed scene's per-frame vectors (the replay's ``vectors/``) against the GT at each frame's pose."""
    for k, frame in enumerate(load_scene(scene_path).scene.frames):
        pose = frame.pose()
        acc.add(read_geojson(vectors_dir / f"{k:06d}.geojson", pose), world_vectors(pose, bev))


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
        "Chamfer-distance AP (%, mean over 0.5 / 1.0 / 1.5 m; evaluation/vector_ap.py). *Global*: the export's "
        "`map.geojson` against the world's map elements cut to the observed cells, both cut into map-aligned windows "
        "the size of the per-frame BEV (each window one frame); *whole map*: the same, the map one set (a road's line "
        "one instance end to end). *Per-frame*: each frame's vectors against the GT of its BEV at its true pose, as "
        "in Table 2.",
        "",
        "| pass | drives | observed km² | global divider | crossing | boundary | **global mIoU** | per-frame mIoU "
        "| global AP divider | crossing | boundary | **global mAP** | whole-map mAP | per-frame mAP |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in record["rows"]:
        g, f = r["global"], r["per_frame"]
        lines.append(
            f"| {r['pass']} | {r['drives']} | {g['observed_km2']:.3f} | {g['iou_divider']:.1f} | "
            f"{g['iou_crossing']:.1f} | {g['iou_boundary']:.1f} | **{g['miou']:.1f}** | {f['miou']:.1f} | "
            f"{_pct(g.get('ap_divider'))} | {_pct(g.get('ap_crossing'))} | {_pct(g.get('ap_boundary'))} | "
            f"**{_pct(g.get('map'))}** | {_pct(g.get('whole_map'))} | {_pct(f.get('map'))} |"
        )
    return "\n".join(lines) + "\n"


def _pct(value: float | None) -> str:
    """An AP cell: one decimal, "–" where not measured or where the class has no GT instance (NaN)."""
    return "–" if value is None or value != value else f"{value:.1f}"


def plot(folder: Path) -> Path:
    """``global-map.png``: global and per-frame mIoU against drives, one colour per world (each record in folder)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax_ap) = plt.subplots(1, 2, figsize=(10.0, 3.8))
    for k, path in enumerate(sorted(folder.glob("*.json"))):
        record = json.loads(path.read_text())
        drives = [r["drives"] for r in record["rows"]]
        for axis, metric in ((ax, "miou"), (ax_ap, "map")):
            if not all(metric in r["global"] for r in record["rows"]):
                continue  # a record from before the AP was measured
            style = dict(color=f"C{k}")
            axis.plot(
                drives,
                [r["global"][metric] for r in record["rows"]],
                "-o",
                label=f"{record['name']}: global map",
                **style,
            )
            axis.plot(
                drives,
                [r["per_frame"][metric] for r in record["rows"]],
                "--",
                marker="x",
                label=f"{record['name']}: per-frame",
                **style,
            )
    ax.set_ylabel("mIoU (%) over the observed cells")
    ax_ap.set_ylabel("Chamfer mAP (%), 0.5 / 1.0 / 1.5 m")
    for axis in (ax, ax_ap):
        axis.set_xlabel("drives that built the map")
        axis.grid(alpha=0.3)
        axis.legend(fontsize=7)
    fig.suptitle(
        "The fleet's map against the GT: the exported global map (solid) and the cars' per-frame maps (dashed)"
    )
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
    world_vectors = VectorGt(world)
    async with httpx.AsyncClient(base_url=url, timeout=120.0) as http:
        for k, scenes in enumerate(passes[: args.passes], start=1):
            t0 = time.monotonic()
            summaries, frame_ap = [], VectorAPAccumulator()
            for path in scenes:
                loaded = load_scene(path)
                writer = f"vehicle-{k:02d}"
                drive = export_dir.parent / "drives" / f"{k:02d}-{loaded.scene.scene_id}"
                options = ReplayOptions(
                    writer=writer,
                    token=_token(url, writer),
                    pictures=False,
                    progress=False,
                    out_dir=drive,
                    vectors=True,
                )
                summaries.append(await replay_scene(loaded, model, http, options))
                add_per_frame(frame_ap, path, drive / "vectors", world_vectors, model.net.config.gt_bev)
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
                "global": score_export(export_dir, world, manifest, _window(model.net.config.gt_bev)),
                "per_frame": {**per_frame(summaries), **_ap_summary(frame_ap)},
                "elements": report.elements,
                "seconds": round(time.monotonic() - t0, 1),
            }
            print(json.dumps(row), flush=True)
            rows.append(row)
    return rows


if __name__ == "__main__":
    sys.exit(main())
