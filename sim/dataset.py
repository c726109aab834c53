"""Multi-traversal datasets: many drives through the same areas over simulated weeks.

Layout of a dataset folder::

    world.json                 the vector map (sim.world.World)
    scenes/<area>-t<k>/        one scene per traversal: scene.json, images/*.jpg, gt/*.png
    splits.json                geography split and chronological scene lists
    manifest.json              what is in it: frames, traversals per area, weather mix, km driven

Splits: **by geography**, Boston-style — a straight line cuts the map (``x = at`` with
the test part east of it by default; west, north or south when the east has no room): the
stretch of road each train area drives lies wholly on one side, more than ``margin`` from the
line, and each test area's on the other (the 35 m default exceeds the BEV half-diagonal, so no
GT cell is shared).  **By time** — every list is
in chronological order, and ``test`` holds only traversals of a test area that has an earlier
traversal (``test_prior`` lists those first traversals: replay them first to build the prior).
``split="naive"`` renders the same scenes but trains on the test areas' odd traversals too and scores
only their even ones: train and test share roads, as in nuScenes' original split (Table 8).

Poses: images and GT come from the true pose; ``scene.json`` records the (optionally noisy)
localised pose, as a real drive would.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import queue
from collections import Counter, defaultdict
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
from PIL import Image
from pydantic import BaseModel, ConfigDict, Field, model_validator
from tqdm import tqdm

from nmp.contract.geometry import BevSpec, Pose
from nmp.contract.scene import WEATHERS, Frame, Scene, save_gt
from nmp.maps.gt import GT_BEV, GT_RANGES, GtRasterizer
from nmp.maps.polyline import cut
from nmp.maps.world import World
from nmp.sim.cameras import nuscenes_rig
from nmp.sim.changes import ChangeSpec, WorldChange, place_change
from nmp.sim.drive import (
    DEFAULT_WEATHER_MIX,
    RoutePath,
    Traversal,
    drive,
    make_traffic,
    random_route,
    route_path,
    speed_profile,
    traversal_schedule,
)
from nmp.sim.localization import PoseError
from nmp.sim.render import Renderer, Vehicle
from nmp.sim.texture import WorldTexture

__all__ = ["Area", "DatasetConfig", "SplitLine", "default_workers", "plan_areas", "write_dataset", "write_scene"]

if TYPE_CHECKING:
    from multiprocessing.queues import Queue

MANIFEST_VERSION = 1


class DatasetConfig(BaseModel):
    """What to generate.  Times in seconds, distances in metres, images ``height × width`` pixels.

    The one definition of a dataset's parameters: ``nmp-sim dataset`` takes its defaults and help
    from these fields, and a training config's ``[data.generate]`` section is this model plus a world.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    areas: int = Field(20, ge=2, description="areas (stretches of road), train and test together")
    traversals: int = Field(5, ge=2, description="drives through each area (a prior needs a past)")
    scene_seconds: float = Field(20.0, gt=0, description="length of each drive (s)")
    hz: float = Field(2.0, gt=0, description="keyframes per second")
    days: float = Field(28.0, gt=0, description="simulated days the traversals are spread over")
    test_fraction: float = Field(0.25, gt=0, lt=1, description="share of areas in the (east) test part")
    split_margin_m: float = Field(35.0, ge=0, description="gap between train and test areas at the split line (m)")
    moving_vehicles: int = Field(6, ge=0, description="moving vehicles around each drive")
    parked_vehicles: int = Field(3, ge=0, description="parked vehicles around each drive")
    height: int = Field(128, gt=0, description="camera image height in pixels")
    width: int = Field(352, gt=0, description="camera image width in pixels")
    supersample: int = Field(1, ge=1, description="rays per pixel along each axis")
    jpeg_quality: int = Field(90, ge=1, le=100)
    pose_error: PoseError = Field(
        default_factory=PoseError, description="localisation error of the poses in scene.json (sim.localization)"
    )
    weather_mix: dict[str, float] = Field(
        default_factory=lambda: dict(DEFAULT_WEATHER_MIX), description="weather → relative frequency"
    )
    gt_range: str = Field(
        "60x30",
        description=f"BEV range of the GT rasters (metres ahead-behind x left-right; one of {', '.join(GT_RANGES)}); "
        "the cameras render at least as far",
    )
    split: Literal["geography", "naive"] = Field(
        "geography",
        description="geography: train and test areas on either side of a line; naive: the same scenes, but the odd "
        "traversals of the test areas train too (train and test share roads, as nuScenes' original split)",
    )
    changes: tuple[ChangeSpec, ...] = Field(
        (), description="changes of the world between traversals (sim.changes): one per chosen area, kinds in turn"
    )
    seed: int = 0

    @property
    def gt_bev(self) -> BevSpec:
        return GT_RANGES[self.gt_range]

    @property
    def render_range_m(self) -> float:
        """How far the cameras draw the ground in detail: 60 m, or the GT range's half-diagonal if farther."""
        bev = self.gt_bev
        return max(60.0, math.ceil(math.hypot(bev.x_range[1] - bev.x_range[0], bev.y_range[1] - bev.y_range[0]) / 2))

    @model_validator(mode="after")
    def _keyframes(self) -> DatasetConfig:
        if self.scene_seconds * self.hz < 1:
            raise ValueError("scene_seconds × hz must give at least one keyframe")
        if self.gt_range not in GT_RANGES:
            raise ValueError(f"gt_range {self.gt_range!r}: use one of {', '.join(GT_RANGES)}")
        late = [c.traversal for c in self.changes if c.traversal >= self.traversals]
        if late:
            raise ValueError(
                f"a change at traversal {late[0]} never shows: the areas have traversals 0..{self.traversals - 1}"
            )
        return self


@dataclass(frozen=True)
class Area:
    """A stretch of road driven again and again: the route's edges, where the drive starts on it, its split."""

    area_id: str
    split: str
    edges: tuple[int, ...]
    start_s: float
    centre: tuple[float, float]


@dataclass(frozen=True)
class SplitLine:
    """The geography split: test areas lie beyond ``axis = at`` on ``test_side`` (+1: east/north, −1: west/south)."""

    axis: str
    at: float
    test_side: int
    margin_m: float

    def side_of(self, points: np.ndarray) -> str | None:
        """``"train"`` / ``"test"`` if all ``points`` ``(N, 2)`` are on one side beyond the margin, else ``None``."""
        v = points[:, 0 if self.axis == "x" else 1] * self.test_side
        at = self.at * self.test_side
        if v.min() > at + self.margin_m:
            return "test"
        if v.max() < at - self.margin_m:
            return "train"
        return None

    def describe(self) -> dict:
        return {
            "axis": self.axis,
            "at_m": round(self.at, 3),
            "test_side": "+" if self.test_side > 0 else "-",
            "margin_m": self.margin_m,
        }


def _driven_end(path: RoutePath, start_s: float, seconds: float) -> float | None:
    """Arc length reached after ``seconds`` from ``start_s`` at the fastest plausible speeds; ``None`` past the end."""
    v = speed_profile(path, 0.98)
    t = np.concatenate([[0.0], np.cumsum(np.diff(path.arc) / np.maximum(v[:-1], 0.5))])
    t_end = float(np.interp(start_s, path.arc, t)) + seconds
    return None if t_end > t[-1] else float(np.interp(t_end, t, path.arc))


def _try_split(
    world: World,
    config: DatasetConfig,
    rng: np.random.Generator,
    line: SplitLine,
    want: dict[str, int],
    weights: np.ndarray,
) -> dict[str, list[Area]]:
    found: dict[str, list[Area]] = {"train": [], "test": []}
    # Start edges for each split: those with a vertex on its side of the line.
    pools = {
        k: np.flatnonzero([any(line.side_of(p[None]) == k for p in e.centerline) for e in world.edges]) for k in want
    }
    for attempt in range(60 * config.areas):
        lacking = [k for k in want if len(found[k]) < want[k] and len(pools[k])]
        if not lacking:
            break
        split = lacking[attempt % len(lacking)]
        pool = pools[split]
        start = int(rng.choice(pool, p=weights[pool] / weights[pool].sum()))
        edges = random_route(world, rng, 30.0 * config.scene_seconds + 20.0, start)
        path = route_path(world, edges)
        # Start somewhere on the first edge that lies on this split's side.
        first = (path.arc >= 2.0) & (path.arc <= world.edges[start].length_m)
        first[first] = [line.side_of(p[None]) == split for p in path.points[first]]
        if not first.any():
            continue
        start_s = float(rng.choice(path.arc[first]))
        end_s = _driven_end(path, start_s + 1.5, config.scene_seconds)
        if end_s is None:
            continue
        # The area is the stretch actually driven, from start_s (± the 1.5 m jitter) to end_s.
        window = (path.arc >= start_s - 2.0) & (path.arc <= end_s + 0.5)
        if line.side_of(path.points[window]) != split:
            continue
        c = path.points[window][window.sum() // 2]
        if any(math.dist(c, a.centre) < 40 for a in found[split]) and rng.random() < 0.8:
            continue  # prefer areas that are not on top of each other
        found[split].append(Area("", split, tuple(edges), start_s, (float(c[0]), float(c[1]))))
    return found


def plan_areas(world: World, config: DatasetConfig, rng: np.random.Generator) -> tuple[list[Area], SplitLine]:
    """Pick the areas and the split line (test part east of it, else west, north, south: the first that fits)."""
    if not world.edges:
        raise ValueError(f"world {world.map_id!r} has no road graph (edges); cannot plan drives")
    mids = np.array([e.centerline.mean(axis=0) for e in world.edges])
    weights = np.array([max(e.length_m, 1e-3) for e in world.edges])
    n_test = max(1, round(config.areas * config.test_fraction))
    want = {"train": config.areas - n_test, "test": n_test}
    tried = []
    for axis, side in (("x", 1), ("x", -1), ("y", 1), ("y", -1)):
        coord = mids[:, 0 if axis == "x" else 1] * side
        order = np.argsort(coord)
        cum = np.cumsum(weights[order]) / weights.sum()
        at = float(coord[order][min(np.searchsorted(cum, 1 - config.test_fraction), len(order) - 1)]) * side
        line = SplitLine(axis, at, side, config.split_margin_m)
        found = _try_split(world, config, rng, line, want, weights)
        if all(len(found[k]) >= want[k] for k in want):
            areas = [a for k in ("train", "test") for a in found[k][: want[k]]]
            return [Area(f"a{i:03d}", a.split, a.edges, a.start_s, a.centre) for i, a in enumerate(areas)], line
        tried.append(f"{axis}{'>' if side > 0 else '<'}{at:.0f} m: {len(found['train'])}+{len(found['test'])}")
    raise ValueError(
        f"could not place {want['train']} train and {want['test']} test areas of {config.scene_seconds:g} s drives "
        f"{config.split_margin_m:g} m clear of a split line in world {world.map_id!r} (found train+test per "
        f"split tried: {'; '.join(tried)}); use a bigger world, fewer areas or shorter scenes"
    )


def _save_jpeg(path: Path, img: np.ndarray, quality: int) -> None:
    Image.fromarray(img).save(path, quality=quality, optimize=True)


def write_scene(
    out: Path,
    world: World,
    poses: Sequence[Pose],
    *,
    scene_id: str,
    weather: str = "clear",
    times: Sequence[float] | None = None,
    recorded: Sequence[Pose] | None = None,
    traffic: Callable[[float], list[Vehicle]] | None = None,
    t0: float = 0.0,
    hz: float = 2.0,
    height: int = 128,
    width: int = 352,
    seed: int = 0,
    jpeg_quality: int = 90,
    renderer: Renderer | None = None,
    gt: GtRasterizer | None = None,
    other_gt: GtRasterizer | None = None,
    gt_bev: BevSpec = GT_BEV,
) -> Scene:
    """Render ``poses`` (the truth) into a scene folder ``out``: ``images/``, ``gt/``, ``scene.json``.

    ``times`` are seconds from the drive start (default ``k / hz``), stamped as ``t0 + time``;
    ``recorded`` poses go into ``scene.json`` (default: the true ones); ``traffic(time)`` places
    the other vehicles; ``other_gt`` rasterises the world before or after a change, and each frame's
    ``changed/*.png`` marks the GT cells where the two differ.  Returns the validated scene.
    """
    if weather not in WEATHERS:
        raise ValueError(f"weather must be one of {WEATHERS}, got {weather!r}")
    cameras = renderer.cameras if renderer is not None else nuscenes_rig(height, width)
    renderer = renderer or Renderer(world, cameras, seed=seed)
    gt = gt or GtRasterizer(world)
    times = [k / hz for k in range(len(poses))] if times is None else list(times)
    recorded = poses if recorded is None else recorded
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "gt").mkdir(exist_ok=True)
    if other_gt is not None:
        (out / "changed").mkdir(exist_ok=True)
    frames = []
    for k, (pose, time_s) in enumerate(zip(poses, times, strict=True)):
        vehicles = traffic(time_s) if traffic is not None else []
        images = renderer.render(pose, weather=weather, vehicles=vehicles, seed=(seed * 1_000_003 + k) & 0x7FFFFFFF)
        paths = {}
        for name, img in images.items():
            rel = f"images/{k:04d}_{name}.jpg"
            _save_jpeg(out / rel, img, jpeg_quality)
            paths[name] = rel
        gt_rel = f"gt/{k:04d}.png"
        truth = gt(pose, gt_bev)
        save_gt(out / gt_rel, truth)
        changed_rel = None
        if other_gt is not None:
            changed_rel = f"changed/{k:04d}.png"
            save_gt(out / changed_rel, truth ^ other_gt(pose, gt_bev))
        frames.append(
            Frame(
                timestamp=round(t0 + time_s, 6),
                ego2global=recorded[k].matrix().tolist(),
                weather=weather,
                images=paths,
                gt=gt_rel,
                changed=changed_rel,
            )
        )
    scene = Scene(
        scene_id=scene_id,
        map_id=world.map_id,
        cameras=cameras,
        frames=frames,
        gt_resolution_m=gt_bev.resolution_m,
        bev_x_range=gt_bev.x_range,
        bev_y_range=gt_bev.y_range,
        synthetic=True,
    )
    (out / "scene.json").write_text(scene.model_dump_json(indent=1))
    return scene


def default_workers() -> int:
    """Worker processes for :func:`write_dataset`: the CPUs this process may use, at most 4."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return max(1, min(cpus, 4))


def write_dataset(
    world: World,
    out: Path,
    config: DatasetConfig | None = None,
    *,
    progress: bool = True,
    workers: int | None = None,
) -> dict:
    """Plan and render a whole dataset into ``out``; returns the manifest (also written to ``manifest.json``).

    ``workers`` processes (default :func:`default_workers`; 1 renders in this process) take one area
    each at a time, so a worker's texture cache stays warm over that area's traversals.  Every scene
    is a function of the world, the config and its traversal only, and the parent merges the records
    in area order: the dataset is byte-identical whatever the number of workers.
    """
    config = DatasetConfig() if config is None else config
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(config.seed)
    areas, split = plan_areas(world, config, rng)
    schedule = traversal_schedule(
        [a.area_id for a in areas],
        config.traversals,
        rng,
        days=config.days,
        weather_mix=config.weather_mix,
        max_lanes=max(e.lanes for e in world.edges),
    )
    world.save(out / "world.json")
    changes = place_changes(world, areas, config)
    # Render area by area (the texture cache then stays warm); the schedule only sets the timestamps.
    tasks = [
        (area, sorted((tr for tr in schedule if tr.area == area.area_id), key=lambda tr: tr.start_time))
        for area in areas
    ]
    workers = min(default_workers() if workers is None else max(1, workers), len(tasks))
    frames_per_scene = int(math.floor(config.scene_seconds * config.hz + 1e-9))
    bar = tqdm(total=len(schedule) * frames_per_scene, unit="frame", desc="rendering", disable=not progress)
    try:
        if workers == 1:
            worker = _AreaWorker(world, out, config, on_scene=bar.update)
            per_area = [worker.render_area(area, trs, changes.get(area.area_id)) for area, trs in tasks]
        else:
            per_area = _render_in_pool(world, out, config, tasks, changes, workers, bar)
    finally:
        bar.close()
    records = [r for area_records in per_area for r in area_records]
    manifest = _manifest(world, config, areas, split, records)
    if config.changes:
        manifest["changes"] = [changes[a.area_id].describe() for a in areas if a.area_id in changes]
        manifest["changes_not_placed"] = [
            a.area_id for a in areas if _wants_change(a, config) and a.area_id not in changes
        ]
    _write_splits(out, areas, split, records, naive=config.split == "naive")
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return manifest


class _AreaWorker:
    """Renders areas of one world; holds the renderer (and so its texture cache) between them."""

    def __init__(
        self, world: World, out: Path, config: DatasetConfig, on_scene: Callable[[int], object] | None = None
    ) -> None:
        self.world, self.out, self.config, self.on_scene = world, out, config, on_scene
        cameras = nuscenes_rig(config.height, config.width)
        # An area's drives sweep ~60 tiles of 32 m; keep a few areas' worth so a traversal never
        # evicts the tiles the next one starts on (LRU over a sequential sweep would).
        texture = WorldTexture(world, seed=config.seed, cache_tiles=192)
        self.renderer = Renderer(
            world,
            cameras,
            supersample=config.supersample,
            seed=config.seed,
            texture=texture,
            range_m=config.render_range_m,
        )
        self.gt = GtRasterizer(world)

    def render_area(self, area: Area, traversals: Sequence[Traversal], change: WorldChange | None = None) -> list[dict]:
        """Every traversal of ``area``; with a ``change``, those from ``change.traversal`` on see the changed world."""
        before = (self.world, self.renderer, self.gt)
        after = before
        if change is not None:
            world = change.apply(self.world)
            texture = WorldTexture(world, seed=self.config.seed, cache_tiles=64)
            cameras = self.renderer.cameras
            renderer = Renderer(
                world,
                cameras,
                supersample=self.config.supersample,
                seed=self.config.seed,
                texture=texture,
                range_m=self.config.render_range_m,
            )
            after = (world, renderer, GtRasterizer(world))
        records = []
        for tr in traversals:
            changed = change is not None and tr.index >= change.traversal
            world, renderer, gt = after if changed else before
            other = None if change is None else (before if changed else after)[2]
            if changed and change.max_lane is not None:
                tr = replace(tr, lane=min(tr.lane, change.max_lane))
            records.append(_write_traversal(self.out, world, area, tr, self.config, renderer, gt, other))
            if change is not None:
                records[-1]["world"] = "changed" if changed else "before"
            if self.on_scene is not None:
                self.on_scene(records[-1]["frames"])
        return records


# Worker-process state, set once per process by _init_worker (the world is pickled once per worker).
_WORKER: _AreaWorker | None = None


def _init_worker(world: World, out: Path, config: DatasetConfig, done: Queue[int]) -> None:
    global _WORKER
    _WORKER = _AreaWorker(world, out, config, on_scene=done.put)


def _render_area_in_worker(area: Area, traversals: list[Traversal], change: WorldChange | None) -> list[dict]:
    assert _WORKER is not None, "_init_worker did not run"
    return _WORKER.render_area(area, traversals, change)


def _render_in_pool(
    world: World,
    out: Path,
    config: DatasetConfig,
    tasks: list[tuple[Area, list[Traversal]]],
    changes: dict[str, WorldChange],
    workers: int,
    bar: tqdm,
) -> list[list[dict]]:
    """Render ``tasks`` (one per area) in ``workers`` spawned processes; results in task order."""
    ctx = multiprocessing.get_context("spawn")  # fork is unsafe with threads (tqdm, torch) in the parent
    done = ctx.Queue()  # frames of every finished scene, for the progress bar

    def drain() -> None:
        while True:
            try:
                bar.update(done.get_nowait())
            except queue.Empty:
                return

    with ProcessPoolExecutor(
        workers, mp_context=ctx, initializer=_init_worker, initargs=(world, out, config, done)
    ) as pool:
        futures = [pool.submit(_render_area_in_worker, area, trs, changes.get(area.area_id)) for area, trs in tasks]
        try:
            pending = set(futures)
            while pending:
                finished, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                drain()
                for f in finished:
                    f.result()  # raise a worker's error now, not after every other area has rendered
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    drain()
    return [f.result() for f in futures]


def _write_traversal(
    out: Path,
    world: World,
    area: Area,
    tr: Traversal,
    config: DatasetConfig,
    renderer: Renderer,
    gt: GtRasterizer,
    other_gt: GtRasterizer | None = None,
) -> dict:
    rng = np.random.default_rng(tr.seed)
    path: RoutePath = route_path(world, area.edges, tr.lane)
    log = drive(
        path,
        duration_s=config.scene_seconds,
        hz=config.hz,
        start_s=area.start_s + rng.uniform(-1.5, 1.5),
        speed_factor=float(rng.uniform(0.75, 0.98)),
        rng=rng,
        pose_error=config.pose_error,
    )
    traffic = make_traffic(world, rng, path, tr.lane, log, moving=config.moving_vehicles, parked=config.parked_vehicles)
    scene_id = f"{area.area_id}-t{tr.index:02d}"
    write_scene(
        out / "scenes" / scene_id,
        world,
        log.poses,
        scene_id=scene_id,
        weather=tr.weather,
        times=log.times,
        recorded=log.recorded,
        traffic=traffic,
        t0=tr.start_time,
        hz=config.hz,
        seed=tr.seed,
        jpeg_quality=config.jpeg_quality,
        renderer=renderer,
        gt=gt,
        other_gt=other_gt,
        gt_bev=config.gt_bev,
    )
    return {
        "scene": f"scenes/{scene_id}/scene.json",
        "area": area.area_id,
        "split": area.split,
        "traversal": tr.index,
        "start_time": tr.start_time,
        "weather": tr.weather,
        "lane": tr.lane,
        "frames": len(log.poses),
        "distance_m": round(log.distance_m, 2),
    }


def _wants_change(area: Area, config: DatasetConfig) -> bool:
    return any(spec.areas == "all" or area.split == "test" for spec in config.changes)


def place_changes(world: World, areas: list[Area], config: DatasetConfig) -> dict[str, WorldChange]:
    """One change per area that wants one (``config.changes``, kinds in turn), where it fits; area id → change."""
    driven = {}
    for a in areas:
        path = route_path(world, a.edges, 0)
        end = _driven_end(path, a.start_s + 1.5, config.scene_seconds) or path.length_m
        driven[a.area_id] = (path, cut(path.points, max(a.start_s - 5.0, 0.0), end))
    out: dict[str, WorldChange] = {}
    wanting = [a for a in areas if _wants_change(a, config)]
    for i, a in enumerate(wanting):
        specs = [s for s in config.changes if s.areas == "all" or a.split == "test"]
        others = [piece for b, (_, piece) in driven.items() if b != a.area_id]
        for j in range(len(specs)):
            spec = specs[(i + j) % len(specs)]
            change = place_change(world, spec, a.area_id, driven[a.area_id][0], a.start_s, others)
            if change is not None:
                out[a.area_id] = change
                break
    return out


def _write_splits(out: Path, areas: list[Area], split: SplitLine, records: list[dict], *, naive: bool = False) -> None:
    """``splits.json``; ``naive``: a test area's odd traversals train too, and only its even ones are scored."""
    chrono = sorted(records, key=lambda r: r["start_time"])

    def trains(r: dict) -> bool:
        return r["split"] == "train" or (naive and r["traversal"] % 2 == 1)

    splits = {
        "kind": "naive" if naive else "geography",
        "geography": {
            "split_line": split.describe(),
            "train_areas": [a.area_id for a in areas if a.split == "train"],
            "test_areas": [a.area_id for a in areas if a.split == "test"],
        },
        "train": [r["scene"] for r in chrono if trains(r)],
        "test_prior": [r["scene"] for r in chrono if r["split"] == "test" and r["traversal"] == 0],
        "test": [r["scene"] for r in chrono if r["split"] == "test" and r["traversal"] > 0 and not trains(r)],
        "chronological": [r["scene"] for r in chrono],
    }
    (out / "splits.json").write_text(json.dumps(splits, indent=1))


def _manifest(world: World, config: DatasetConfig, areas: list[Area], split: SplitLine, records: list[dict]) -> dict:
    per_area: dict[str, dict] = defaultdict(lambda: {"traversals": 0, "frames": 0})
    for r in records:
        a = per_area[r["area"]]
        a["traversals"] += 1
        a["frames"] += r["frames"]
    weather_frames = Counter()
    for r in records:
        weather_frames[r["weather"]] += r["frames"]
    frames = sum(r["frames"] for r in records)
    return {
        "version": MANIFEST_VERSION,
        "map_id": world.map_id,
        "world": "world.json",
        "attribution": world.attribution,
        "config": config.model_dump(mode="json"),
        "scenes": len(records),
        "frames": frames,
        "km_driven": round(sum(r["distance_m"] for r in records) / 1000, 3),
        "time_span": [min(r["start_time"] for r in records), max(r["start_time"] for r in records)],
        "split_line": split.describe(),
        "splits": {
            s: {
                "areas": sum(a.split == s for a in areas),
                "frames": sum(r["frames"] for r in records if r["split"] == s),
            }
            for s in ("train", "test")
        },
        "weather_frames": {w: weather_frames.get(w, 0) for w in WEATHERS},
        "areas": {
            a.area_id: {"split": a.split, "centre": [round(c, 2) for c in a.centre], **per_area[a.area_id]}
            for a in areas
        },
        "traversals": records,
    }
