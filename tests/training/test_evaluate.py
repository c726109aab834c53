"""Evaluation cannot leak: a frame never reads its own (or a later) observation, and frames go in time order."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from nmp.contract.geometry import Pose
from nmp.model.testing import tiny_config
from nmp.training.data import FrameRef
from nmp.training.evaluate import OutOfOrderError, check_time_order, evaluate_models
from tests.support.standins import StandIn

CONFIG = tiny_config("nmp")
AREAS, TRAVERSALS, FRAMES = 2, 3, 4


class Recorder(StandIn):
    """Stands in for an NMP model: p_t = o (replace), and records what each fusion call read as p_{t-1}."""

    def __init__(self) -> None:
        self.config = CONFIG
        self.calls: list[tuple[float, float]] = []  # (marker of the current frame, largest marker in its prior)

    def fuse(self, current: torch.Tensor, prior: torch.Tensor) -> SimpleNamespace:
        for o, p in zip(current, prior):
            self.calls.append((float(o.max()), float(p.max())))
        return SimpleNamespace(prior_next=current)

    def decode(self, features: torch.Tensor) -> torch.Tensor:
        return torch.zeros(features.shape[0], 3, *CONFIG.gt_bev.shape)


def _refs() -> list[FrameRef]:
    """Every area's traversals in time order; each frame's features are filled with its own rising marker."""
    refs = []
    for t in range(TRAVERSALS):
        for a in range(AREAS):
            for k in range(FRAMES):
                refs.append(FrameRef(f"a{a}-t{t}", k, f"a{a}", t, "clear", float(k) * 0.5))
    return refs


class World:
    """The parts of SimDataset and FeatureCache that evaluation reads: markers as features, one pose per area."""

    map_id = "m"

    def __init__(self, refs: list[FrameRef]) -> None:
        self.marker = {r: float(n + 1) for n, r in enumerate(refs)}

    def record(self, scene: str) -> dict:
        area, t = scene.split("-t")
        return {"area": area, "traversal": int(t), "start_time": 100.0 * int(t) + int(area[1:])}

    def features(self, ref: FrameRef) -> np.ndarray:
        return np.full((CONFIG.channels, *CONFIG.bev.shape), self.marker[ref], dtype=np.float16)

    def gt(self, ref: FrameRef) -> np.ndarray:
        return np.zeros((3, *CONFIG.gt_bev.shape), dtype=bool)

    def pose(self, ref: FrameRef) -> Pose:
        return Pose(500.0 * int(ref.area[1:]), 0.0, 0.0)


def _evaluate(refs: list[FrameRef]) -> Recorder:
    world = World(refs)
    nmp = Recorder()
    models = SimpleNamespace(base=Recorder(), baseline=Recorder(), nmp=nmp)
    scored = {r.scene for r in refs if r.traversal > 0}
    evaluate_models(models, world, world, refs, scored, progress=False)
    return nmp


def test_no_frame_reads_its_own_or_a_later_observation() -> None:
    nmp = _evaluate(_refs())
    reads = [(own, seen) for own, seen in nmp.calls if seen > 0]
    assert reads, "the prior was never read: the test would pass vacuously"
    assert all(seen < own for own, seen in nmp.calls)
    # ... and the prior is used: a later frame of the same area reads what the frame before it wrote
    assert any(seen == own - 1 for own, seen in nmp.calls)


def test_intra_trip_starts_every_traversal_empty_and_inter_trip_does_not() -> None:
    refs = _refs()
    nmp = _evaluate(refs)
    n = len(refs)
    no_prior, inter, intra = nmp.calls[:n], nmp.calls[n : 2 * n], nmp.calls[2 * n : 3 * n]
    assert all(seen == 0 for _, seen in no_prior)
    firsts = [k for k, r in enumerate(refs) if r.index == 0]
    assert all(intra[k][1] == 0 for k in firsts)
    assert any(inter[k][1] > 0 for k in firsts if refs[k].traversal > 0)


def test_frames_out_of_time_order_are_refused() -> None:
    refs = _refs()
    world = World(refs)
    check_time_order(world, refs)
    swapped = [refs[1], refs[0], *refs[2:]]
    with pytest.raises(OutOfOrderError, match="time order"):
        check_time_order(world, swapped)
    later_drive_first = [replace(r) for r in refs[AREAS * FRAMES :]] + refs[: AREAS * FRAMES]
    with pytest.raises(OutOfOrderError):
        evaluate_models(
            SimpleNamespace(base=Recorder(), baseline=Recorder(), nmp=Recorder()),
            world,
            world,
            later_drive_first,
            set(),
            progress=False,
        )
