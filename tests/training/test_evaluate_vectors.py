"""Vector AP per method: an oracle decoder scores AP 100; +NMP sees only what earlier drives wrote, in time order."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from nmp.contract.geometry import Pose
from nmp.maps.gt import GtRasterizer
from nmp.maps.world import Line, World
from nmp.model import NMPModel
from nmp.model.testing import tiny_config
from nmp.training.data import FrameRef
from nmp.training.evaluate import ModelSet, OutOfOrderError
from nmp.training.evaluate_vectors import evaluate_vectors
from tests.support.standins import StandIn

CONFIG = tiny_config("nmp")  # BEV 12 m × 6 m; decoder grid 0.15 m (40 × 80 cells)
AREAS, TRAVERSALS, FRAMES = 2, 2, 3
SPACING_M = 20.0  # between a traversal's frames: wider than the 12 m footprint, so they share no prior cells
AREA_Y_M = 200.0  # between the areas' roads


CROSSING_AHEAD_M = (-4.0, 0.0, 3.0)  # per frame: the frames differ by more than the largest AP threshold
DIVIDER_LEFT_M = (-1.0, 1.0)  # per area


def _world() -> World:
    """Per area a straight road along x: a divider, two curbs, and a 2 m crossing in each frame's footprint.

    No two frames look alike in their ego frames, so GT cut at the wrong pose does not match.
    """
    dividers, boundaries, crossings = [], [], []
    length = SPACING_M * FRAMES
    for a in range(AREAS):
        y = AREA_Y_M * a
        dividers.append(Line(np.array([[-10.0, y + DIVIDER_LEFT_M[a]], [length, y + DIVIDER_LEFT_M[a]]])))
        boundaries += [Line(np.array([[-10.0, y + s], [length, y + s]])) for s in (-2.2, 2.2)]
        for k, ahead in enumerate(CROSSING_AHEAD_M):
            x0, x1 = SPACING_M * k + ahead, SPACING_M * k + ahead + 2.0
            crossings.append(np.array([[x0, y - 2.2], [x1, y - 2.2], [x1, y + 2.2], [x0, y + 2.2]]))
    return World("m", dividers=dividers, boundaries=boundaries, crossings=crossings)


def _refs() -> list[FrameRef]:
    """Every area's traversals in time order (traversal by traversal, areas interleaved)."""
    return [
        FrameRef(f"a{a}-t{t}", k, f"a{a}", t, "clear", 0.5 * k)
        for t in range(TRAVERSALS)
        for a in range(AREAS)
        for k in range(FRAMES)
    ]


class Dataset:
    """The parts of SimDataset and FeatureCache the evaluation reads: features carry the frame's number."""

    map_id = "m"

    def __init__(self, root: Path, refs: list[FrameRef], changes: list[dict] | None = None) -> None:
        self.root = root
        self.world = _world()
        self.world.save(root / "world.json")
        self.manifest = {"map_id": "m", "world": "world.json", **({"changes": changes} if changes else {})}
        self.refs = refs
        self.number = {r: n + 1 for n, r in enumerate(refs)}
        self.raster = GtRasterizer(self.world)

    def record(self, scene: str) -> dict:
        area, t = scene.split("-t")
        return {"area": area, "traversal": int(t), "start_time": 100.0 * int(t) + int(area[1:])}

    def features(self, ref: FrameRef) -> np.ndarray:
        out = np.zeros((CONFIG.channels, *CONFIG.bev.shape), dtype=np.float16)
        out[0] = self.number[ref]
        return out

    def pose(self, ref: FrameRef) -> Pose:
        return Pose(SPACING_M * ref.index, AREA_Y_M * int(ref.area[1:]), 0.0)

    def gt_logits(self, number: int) -> torch.Tensor:
        """The raster GT of frame ``number`` as confident logits: what a perfect decoder outputs."""
        masks = self.raster(self.pose(self.refs[number - 1]), CONFIG.gt_bev)
        return torch.from_numpy(np.where(masks, 10.0, -10.0).astype(np.float32))


class Decoder(StandIn):
    """Stands in for a model: ``oracle`` decodes the GT, ``blind`` nothing, ``from_prior`` the GT only where
    the prior it fused covered its footprint (channel 1 of ``p_t`` records that coverage)."""

    def __init__(self, data: Dataset, kind: str, uses_prior: bool = False) -> None:
        self.data, self.kind = data, kind
        self.config = tiny_config("nmp" if uses_prior else "baseline")

    def fuse(self, current: torch.Tensor, prior: torch.Tensor) -> SimpleNamespace:
        out = current.clone()
        out[:, 1] = (prior.abs().sum(dim=1) > 0).float()
        return SimpleNamespace(prior_next=out)

    def decode(self, features: torch.Tensor) -> torch.Tensor:
        rows = []
        for f in features:
            number = round(float(f[0].max()))
            sees = self.kind == "oracle" or (self.kind == "from_prior" and float(f[1].mean()) > 0.9)
            rows.append(self.data.gt_logits(number) if sees else torch.full((3, *CONFIG.gt_bev.shape), -10.0))
        return torch.stack(rows)


def _models(data: Dataset, baseline: str, nmp: str, base: str = "blind") -> SimpleNamespace:
    return SimpleNamespace(base=Decoder(data, base), baseline=Decoder(data, baseline), nmp=Decoder(data, nmp, True))


def _later(refs: list[FrameRef]) -> set[str]:
    return {r.scene for r in refs if r.traversal > 0}


def test_an_oracle_decoder_scores_ap_100_and_a_blind_one_0(tmp_path: Path) -> None:
    refs = _refs()
    data = Dataset(tmp_path, refs)
    models = _models(data, baseline="oracle", nmp="blind", base="oracle")
    out = evaluate_vectors(models, data, data, refs, _later(refs), methods=("base", "baseline", "nmp"), progress=False)
    json.dumps(out)  # JSON-ready
    scored = AREAS * (TRAVERSALS - 1) * FRAMES
    assert out["frames"] == scored and out["replayed_frames"] == len(refs)
    oracle, blind = out["methods"]["baseline"], out["methods"]["nmp"]
    assert oracle["frames"] == blind["frames"] == scored
    for name in ("divider", "crossing", "boundary"):
        assert oracle[f"gt_{name}"] >= scored  # every frame sees each class: the test is not vacuous
        assert oracle[f"pred_{name}"] == oracle[f"gt_{name}"]
        assert blind[f"pred_{name}"] == 0
    assert out["methods"]["base"]["map"] == pytest.approx(100.0)
    assert oracle["map"] == pytest.approx(100.0) and blind["map"] == 0.0
    assert out["gain"]["map"] == pytest.approx(-100.0) and out["gain"]["ap_crossing@0.5"] == pytest.approx(-100.0)
    assert not any(k.startswith(("gt_", "pred_")) or k == "frames" for k in out["gain"])
    table = out["ap"]["baseline"]
    assert list(table) == ["divider", "crossing", "boundary", "mAP"]
    assert all(list(row) == ["0.5", "1.0", "1.5", "mean"] for row in table.values())
    assert all(v == pytest.approx(100.0) for row in table.values() for v in row.values())
    assert out["ap"]["nmp"]["divider"]["1.0"] == 0.0


def test_nmp_sees_what_earlier_drives_wrote_and_never_its_own_observation(tmp_path: Path) -> None:
    """``from_prior`` decodes a frame only when an earlier drive mapped its footprint.

    Scored on the later traversal: AP 100 (the prior was built by replaying the first one, in time
    order, at the true poses).  Scored on both traversals: AP 50 exactly, since the first drive's
    frames read an empty prior — a frame that saw its own observation would make it 100.
    """
    refs = _refs()
    data = Dataset(tmp_path, refs)
    models = _models(data, baseline="from_prior", nmp="from_prior")
    later = evaluate_vectors(models, data, data, refs, _later(refs), progress=False)
    assert "base" not in later["methods"]  # stage 1 only when asked for
    assert later["methods"]["nmp"]["map"] == pytest.approx(100.0)
    assert later["methods"]["baseline"]["map"] == 0.0  # same decoder, but the baseline never gets a prior
    assert later["gain"]["map"] == pytest.approx(100.0)

    every = evaluate_vectors(models, data, data, refs, {r.scene for r in refs}, progress=False)
    assert every["frames"] == len(refs)
    for name in ("divider", "crossing", "boundary"):
        assert every["methods"]["nmp"][f"ap_{name}"] == pytest.approx(50.0)


def test_frames_out_of_time_order_are_refused(tmp_path: Path) -> None:
    refs = _refs()
    data = Dataset(tmp_path, refs)
    later_drive_first = refs[AREAS * FRAMES :] + refs[: AREAS * FRAMES]
    with pytest.raises(OutOfOrderError, match="time order"):
        evaluate_vectors(_models(data, "oracle", "oracle"), data, data, later_drive_first, set(), progress=False)
    with pytest.raises(ValueError, match="subset"):
        evaluate_vectors(_models(data, "oracle", "oracle"), data, data, refs, set(), methods=("nmp_intra",))


def test_frames_of_a_changed_area_after_its_change_are_replayed_but_not_scored(tmp_path: Path) -> None:
    """world.json is the world before the change: its GT would be the old road there."""
    refs = _refs()
    data = Dataset(tmp_path, refs, changes=[{"area": "a1", "kind": "relane", "traversal": 1, "at": [0.0, 0.0]}])
    out = evaluate_vectors(_models(data, "oracle", "from_prior"), data, data, refs, _later(refs), progress=False)
    assert out["frames"] == FRAMES and out["changed_frames_left_out"] == FRAMES  # area a0's later drive only
    assert out["methods"]["nmp"]["map"] == pytest.approx(100.0)


def test_real_tiny_models_run_end_to_end(tmp_path: Path) -> None:
    """Shapes and types with real (untrained) models sharing one encoder, as ModelSet checks."""
    torch.manual_seed(0)
    base = NMPModel(tiny_config("baseline")).eval()
    baseline, nmp = NMPModel(tiny_config("baseline")).eval(), NMPModel(CONFIG).eval()
    for m in (baseline, nmp):
        m.encoder.load_state_dict(base.encoder.state_dict())
    models = ModelSet(base, baseline, nmp)
    refs = _refs()
    data = Dataset(tmp_path, refs)
    out = evaluate_vectors(models, data, data, refs, _later(refs), methods=("base", "baseline", "nmp"), progress=False)
    json.dumps(out)
    assert set(out["methods"]) == {"base", "baseline", "nmp"}
    for summary in out["methods"].values():
        assert summary["frames"] == out["frames"] and summary["gt_boundary"] > 0
        assert all(math.isnan(v) or 0.0 <= v <= 100.0 for k, v in summary.items() if k.startswith(("ap_", "map")))


class Moderate(Decoder):
    """The oracle with unconfident logits: the GT as ±0.4 (probabilities 0.60 / 0.40), not ±10."""

    def decode(self, features: torch.Tensor) -> torch.Tensor:
        return super().decode(features) * 0.04


def test_moderate_logits_still_vectorise(tmp_path: Path) -> None:
    """Vectorising thresholds the sigmoid of the logits: an oracle emitting logits ±0.4 still scores mAP 100
    (the logits themselves, read as probabilities, would be below 0.5 everywhere)."""
    refs = _refs()
    data = Dataset(tmp_path, refs)
    oracle = Moderate(data, "oracle")
    first = torch.from_numpy(data.features(refs[0]).astype(np.float32))[None]
    assert float(oracle.decode(first).abs().max()) == pytest.approx(0.4)
    models = SimpleNamespace(base=oracle, baseline=oracle, nmp=Moderate(data, "oracle", True))
    out = evaluate_vectors(models, data, data, refs, _later(refs), methods=("base", "baseline", "nmp"), progress=False)
    for method in ("base", "baseline", "nmp"):
        assert out["methods"][method]["map"] == pytest.approx(100.0), method


def test_each_vector_method_is_scored_from_its_own_model(tmp_path: Path) -> None:
    """Stage 1 blind, the matched baseline an oracle, +NMP blind: mAP 0 / 100 / 0."""
    refs = _refs()
    data = Dataset(tmp_path, refs)
    models = _models(data, baseline="oracle", nmp="blind", base="blind")
    out = evaluate_vectors(models, data, data, refs, _later(refs), methods=("base", "baseline", "nmp"), progress=False)
    got = {m: out["methods"][m]["map"] for m in ("base", "baseline", "nmp")}
    assert got == pytest.approx({"base": 0.0, "baseline": 100.0, "nmp": 0.0})
