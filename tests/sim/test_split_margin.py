"""The geography split keeps a gap: no train or test frame lies within the margin of the split line.

Checked with plain geometry here (signed distance of each ego position to the line), not with
``SplitLine.side_of``, on splits and a dataset the real code produces; ``side_of`` itself on points placed
by hand either side of a line.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from nmp.contract.scene import load_scene
from nmp.sim.dataset import DatasetConfig, SplitLine, plan_areas, write_dataset
from nmp.sim.drive import route_path
from nmp.sim.example import straight_road

MARGIN_M = 10.0
# Two 1 s drives on the 120 m example road with a 10 m gap either side of the line: with the margin ignored,
# some of these seeds put a drive within a few metres of the line.
CONFIG = DatasetConfig(
    areas=2,
    traversals=2,
    scene_seconds=1.0,
    split_margin_m=MARGIN_M,
    test_fraction=0.5,
    moving_vehicles=0,
    parked_vehicles=0,
    height=32,
    width=88,
)
SEEDS = range(8)


def _signed_distance(points: np.ndarray, axis: str, at: float, test_side: int) -> np.ndarray:
    """Distance (m) of ``points`` ``(N, 2)`` to the line ``axis = at``: positive on the test side, else negative."""
    normal = np.array([1.0, 0.0]) if axis == "x" else np.array([0.0, 1.0])
    on_line = normal * at
    return (np.asarray(points, dtype=np.float64) - on_line) @ normal * np.sign(test_side)


def _assert_clear(distances: dict[str, list[float]], margin: float, where: str) -> None:
    assert distances["train"] and distances["test"], f"{where}: a split is empty: {distances}"
    train, test = max(distances["train"]), min(distances["test"])
    assert train < -margin, f"{where}: a train position {-train:.2f} m from the split line (margin {margin} m)"
    assert test > margin, f"{where}: a test position {test:.2f} m from the split line (margin {margin} m)"


@pytest.mark.parametrize("seed", SEEDS)
def test_planned_areas_keep_the_margin(seed: int) -> None:
    """Every area's driven stretch (from 2 m before its start to 14 m/s × scene length after) clears the margin."""
    world = straight_road()
    areas, line = plan_areas(world, CONFIG, np.random.default_rng(seed))
    assert line.margin_m == MARGIN_M
    distances: dict[str, list[float]] = {"train": [], "test": []}
    for area in areas:
        path = route_path(world, area.edges)
        driven = (path.arc > area.start_s - 2.0) & (path.arc < area.start_s + 14.0 * CONFIG.scene_seconds)
        assert driven.sum() >= 2
        d = _signed_distance(path.points[driven], line.axis, line.at, line.test_side)
        distances[area.split].extend(d.tolist())
    _assert_clear(distances, MARGIN_M, f"seed {seed}")


@pytest.fixture(scope="module", params=[5, 7])
def dataset(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp(f"split-{request.param}")
    write_dataset(straight_road(), out, CONFIG.model_copy(update={"seed": request.param}), progress=False, workers=1)
    return out


def test_dataset_frames_keep_the_margin(dataset: Path) -> None:
    """Every keyframe's ego position in the scenes of ``splits.json``: train ones on one side beyond the margin,
    test and test-prior ones on the other."""
    splits = json.loads((dataset / "splits.json").read_text())
    line = splits["geography"]["split_line"]
    test_side = 1 if line["test_side"] == "+" else -1
    distances: dict[str, list[float]] = {"train": [], "test": []}
    for name, side in (("train", "train"), ("test_prior", "test"), ("test", "test")):
        assert splits[name], f"splits.json {name!r} is empty"
        for rel in splits[name]:
            for frame in load_scene(dataset / rel).scene.frames:
                xy = np.array(frame.ego2global)[:2, 3]
                distances[side].extend(_signed_distance(xy[None], line["axis"], line["at_m"], test_side).tolist())
    # at_m is rounded to the millimetre in splits.json
    _assert_clear(distances, MARGIN_M - 1e-3, dataset.name)
    assert set(splits["train"]).isdisjoint(splits["test"] + splits["test_prior"])


@pytest.mark.parametrize("axis", ["x", "y"])
@pytest.mark.parametrize("test_side", [1, -1])
def test_side_of_keeps_the_margin_on_both_sides(axis: str, test_side: int) -> None:
    """Points within the margin of the line, on either side, belong to neither split; beyond it, to the split
    of their side (the test side is ``test_side``, the train side the other)."""
    line = SplitLine(axis=axis, at=100.0, test_side=test_side, margin_m=MARGIN_M)

    def at(*offsets: float) -> np.ndarray:
        """Points at signed ``offsets`` (m) from the line, positive towards the test side."""
        along = 100.0 + test_side * np.asarray(offsets)
        across = np.full_like(along, 7.0)
        return np.stack([along, across] if axis == "x" else [across, along], axis=1)

    for d in (0.5, 3.0, 8.0, 9.9):
        assert line.side_of(at(d)) is None, f"{d} m on the test side"
        assert line.side_of(at(-d)) is None, f"{d} m on the train side"
    assert line.side_of(at(10.5, 30.0)) == "test"
    assert line.side_of(at(-10.5, -30.0)) == "train"
    assert line.side_of(at(-30.0, 30.0)) is None  # across the line
    assert line.side_of(at(-30.0, -8.0)) is None  # one point within the margin
