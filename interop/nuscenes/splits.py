"""Splits of imported scenes into the project's lists (``train``, ``test_prior``, ``test``) and areas.

Three sources, each giving one dataset folder per location (docs/datasets.md):

* ``nuscenes`` — the original split: the devkit's published scene lists (``train``/``val``, or
  ``mini_train``/``mini_val`` for v1.0-mini), read from the devkit itself at import time
  (:func:`interop.nuscenes.devkit.official_splits`); ``val`` is scored whole, the prior starting
  empty (``test_prior`` is empty), as the paper evaluates it.
* ``geo`` — geography-disjoint, the paper's "Boston split" (Table 8) on ``boston-seaport`` and the
  same rule in every other city: a straight line cuts the city as in the simulator's split
  (:class:`sim.dataset.SplitLine`); a scene belongs to a side when every pose of it lies more than
  the margin (35 m, beyond the BEV half-diagonal) from the line, and scenes near the line are left
  out.  Test areas with a single drive are left out too, so every scored scene has a historical
  trip, which is the paper's criterion.
* custom — a devkit custom-split file ``<version>/splits.json`` (split → scene names, the format
  of ``nuscenes.utils.splits.get_scenes_of_custom_split``) with ``<name>_train``,
  ``<name>_test_prior`` and ``<name>_test``, and optionally ``<name>_area_<id>`` per area; the
  exporter writes one named ``nmp``.

Areas (the drives that share road, so one builds the prior the next reads) are, unless a custom
split names them, groups of scenes whose BEV footprints overlap (the paper's proximity measure):
two scenes are linked when the overlap of their 60 × 30 m footprints is at least
``AREA_OVERLAP`` of the smaller one, and an area is a connected group.  Traversal ``k`` of an area
is its ``k``-th scene in time.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.strtree import STRtree

from nmp.contract.geometry import BevSpec, Pose
from nmp.interop.nuscenes.tables import NuScenesFormatError
from nmp.sim.dataset import SplitLine

__all__ = ["AREA_OVERLAP", "SceneSplit", "SceneTrack", "areas_of", "custom_splits", "geography_split", "official_split"]

AREA_OVERLAP = 0.2
"""Share of the smaller footprint two scenes must share to be drives through one area."""


@dataclass(frozen=True)
class SceneTrack:
    """What splitting needs of a scene: name, location, start (s) and the ego positions ``(N, 2)`` and yaws."""

    name: str
    location: str
    start_time: float
    poses: tuple[Pose, ...]

    @property
    def points(self) -> np.ndarray:
        return np.array([(p.x, p.y) for p in self.poses])

    def footprint(self, bev: BevSpec) -> Polygon:
        """Union of the BEV rectangles at every pose: the ground the scene's GT covers."""
        return shapely.union_all([Polygon(p.ego_to_global(bev.corners())) for p in self.poses])


@dataclass(frozen=True)
class SceneSplit:
    """One split of one location: scene names in time order, and each scene's ``(area, traversal)``."""

    name: str
    location: str
    train: tuple[str, ...]
    test_prior: tuple[str, ...]
    test: tuple[str, ...]
    areas: dict[str, tuple[str, int]]

    def role(self, scene: str) -> str:
        return "train" if scene in self.train else "test"

    @property
    def scenes(self) -> list[str]:
        return [*self.train, *self.test_prior, *self.test]


def areas_of(tracks: Sequence[SceneTrack], bev: BevSpec, *, prefix: str = "a") -> dict[str, tuple[str, int]]:
    """Group ``tracks`` into areas by footprint overlap; scene name → ``(area id, traversal index)``."""
    tracks = sorted(tracks, key=lambda t: (t.start_time, t.name))
    feet = [t.footprint(bev) for t in tracks]
    parent = list(range(len(tracks)))

    def root(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    if feet:
        left, right = STRtree(feet).query(feet, predicate="intersects")
        for a, b in zip(left, right):
            if a < b:
                shared = feet[a].intersection(feet[b]).area
                if shared >= AREA_OVERLAP * min(feet[a].area, feet[b].area):
                    parent[root(b)] = root(a)
    ids: dict[int, str] = {}
    counts: dict[int, int] = {}
    out = {}
    for k, t in enumerate(tracks):  # in time order: areas numbered by their first drive
        r = root(k)
        ids.setdefault(r, f"{prefix}{len(ids):03d}")
        out[t.name] = (ids[r], counts.get(r, 0))
        counts[r] = counts.get(r, 0) + 1
    return out


def _by_time(tracks: Sequence[SceneTrack], names: set[str]) -> tuple[str, ...]:
    return tuple(t.name for t in sorted(tracks, key=lambda t: (t.start_time, t.name)) if t.name in names)


def official_split(
    tracks: Sequence[SceneTrack], lists: dict[str, list[str]], version: str, bev: BevSpec
) -> list[SceneSplit]:
    """The original nuScenes split per location, from the devkit's ``lists`` (``create_splits_scenes()``)."""
    train_key, val_key = ("mini_train", "mini_val") if version.endswith("mini") else ("train", "val")
    train, val = set(lists[train_key]), set(lists[val_key])
    out = []
    for location in sorted({t.location for t in tracks}):
        here = [t for t in tracks if t.location == location and t.name in train | val]
        if here:
            names = {t.name for t in here}
            out.append(
                SceneSplit(
                    "nuscenes",
                    location,
                    _by_time(here, names & train),
                    (),
                    _by_time(here, names & val),
                    areas_of(here, bev),
                )
            )
    return out


def geography_split(
    tracks: Sequence[SceneTrack], bev: BevSpec, *, test_fraction: float = 0.47, margin_m: float = 35.0
) -> list[SceneSplit]:
    """Per location, a straight line with ~``test_fraction`` of the frames beyond it (see the module doc).

    The default fraction is the paper's Boston split (6504 test of 13 858 samples).  Of the four
    cuts (test part east, west, north, south) the one that scores the most frames wins; a location
    where no cut leaves both a train scene and a scored test scene gets no split.
    """
    out = []
    for location in sorted({t.location for t in tracks}):
        here = [t for t in tracks if t.location == location]
        best: tuple[int, SceneSplit] | None = None
        for axis, side in (("x", 1), ("x", -1), ("y", 1), ("y", -1)):
            coords = np.concatenate([t.points[:, 0 if axis == "x" else 1] for t in here]) * side
            at = float(np.quantile(coords, 1 - test_fraction)) * side
            line = SplitLine(axis, at, side, margin_m)
            sides = {t.name: line.side_of(t.points) for t in here}
            train = [t for t in here if sides[t.name] == "train"]
            test = [t for t in here if sides[t.name] == "test"]
            areas = {**areas_of(train, bev, prefix="a"), **areas_of(test, bev, prefix="b")}
            per_area: dict[str, int] = {}
            for t in test:
                per_area[areas[t.name][0]] = per_area.get(areas[t.name][0], 0) + 1
            test = [t for t in test if per_area[areas[t.name][0]] > 1]  # a scored scene needs a past
            first = {t.name for t in test if areas[t.name][1] == 0}
            later = {t.name for t in test} - first
            scored = sum(len(t.poses) for t in test if t.name in later)
            if train and later and (best is None or scored > best[0]):
                split = SceneSplit(
                    "geo",
                    location,
                    _by_time(train, {t.name for t in train}),
                    _by_time(test, first),
                    _by_time(test, later),
                    {k: v for k, v in areas.items() if k in sides},
                )
                best = (scored, split)
        if best is not None:
            out.append(best[1])
    return out


def custom_splits(dataroot: Path, version: str, tracks: Sequence[SceneTrack], bev: BevSpec) -> list[SceneSplit]:
    """Splits named in the dataroot's ``<version>/splits.json`` (devkit custom-split format), per location."""
    path = Path(dataroot) / version / "splits.json"
    if not path.is_file():
        return []
    what = f"{version}/splits.json"
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise NuScenesFormatError(f"{what}: not readable JSON ({exc})") from None
    if not isinstance(doc, dict) or not all(
        isinstance(v, list) and all(isinstance(s, str) for s in v) for v in doc.values()
    ):
        raise NuScenesFormatError(f"{what}: must map split names to lists of scene names")
    known = {t.name for t in tracks}
    for key, names in doc.items():
        if unknown := [s for s in names if s not in known]:
            raise NuScenesFormatError(f"{what}: field {key}: no scene named {unknown[0]!r} in the scene table")
    out = []
    for name in sorted({k[: -len("_test")] for k in doc if k.endswith("_test")}):
        train, prior, test = (set(doc.get(f"{name}_{s}", [])) for s in ("train", "test_prior", "test"))
        named = {k[len(f"{name}_area_") :]: v for k, v in doc.items() if k.startswith(f"{name}_area_")}
        for location in sorted({t.location for t in tracks}):
            here = [t for t in tracks if t.location == location and t.name in train | prior | test]
            if not here:
                continue
            if named:
                areas = {}
                for area, scenes in named.items():
                    for k, s in enumerate(_by_time(here, set(scenes))):
                        areas[s] = (area, k)
                if missing := [t.name for t in here if t.name not in areas]:
                    raise NuScenesFormatError(
                        f"{what}: scene {missing[0]!r} is in split {name} but in no {name}_area_*"
                    )
            else:
                areas = areas_of(here, bev)
            out.append(
                SceneSplit(name, location, _by_time(here, train), _by_time(here, prior), _by_time(here, test), areas)
            )
    return out
