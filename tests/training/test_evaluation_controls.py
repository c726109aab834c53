"""Controls on the scoring path of ``evaluate_models``: each method is scored from its own logits, on the whole raster.

The models are stubs whose predictions are known exactly (a set of GT columns, or a function of whether
the prior they fused was empty), the frames sit in a real :class:`FeatureCache` folder, and the expected
IoUs are worked out here by hand, so a method scored from another method's logits, or an IoU computed on
part of the raster only, gives a different number.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch

from nmp.contract.geometry import BevSpec
from nmp.model.testing import tiny_config
from nmp.training.data import FrameRef
from nmp.training.evaluate import METHODS, evaluate_models
from nmp.training.features import FeatureCache
from tests.support.standins import StandIn

CLASS_KEYS = ("iou_divider", "iou_crossing", "iou_boundary", "miou")


def _refs(areas: int, traversals: int, frames: int) -> list[FrameRef]:
    """Every area's traversals in time order (traversal ``t`` of area ``a`` starts at ``100 t + a``)."""
    return [
        FrameRef(f"a{a}-t{t}", k, f"a{a}", t, "clear", 0.5 * k)
        for t in range(traversals)
        for a in range(areas)
        for k in range(frames)
    ]


class Dataset:
    """The part of ``SimDataset`` that ``evaluate_models`` reads (scene records, map id)."""

    map_id = "m"

    def record(self, scene: str) -> dict[str, Any]:
        area, t = scene.split("-t")
        return {"area": area, "traversal": int(t), "start_time": 100.0 * int(t) + int(area[1:])}


def _write_cache(folder: Path, config: Any, refs: list[FrameRef], gt: np.ndarray) -> FeatureCache:
    """A feature cache folder as ``FeatureCache.build`` writes it: zero features, ``gt`` for every frame, one
    pose per area (areas 500 m apart, so their priors never overlap)."""
    folder.mkdir(parents=True, exist_ok=True)
    shape = (config.channels, *config.bev.shape)
    feats = np.memmap(folder / "features.f16", dtype=np.float16, mode="w+", shape=(len(refs), *shape))
    feats[:] = 0
    feats.flush()
    del feats
    packed = np.packbits(np.broadcast_to(gt, (len(refs), *gt.shape)).reshape(len(refs), -1), axis=1)
    np.save(folder / "gt.npy", packed)
    np.save(folder / "poses.npy", np.array([(500.0 * int(r.area[1:]), 0.0, 0.0) for r in refs]))
    meta = {"digest": "stub", "shape": shape, "gt_shape": gt.shape, "frames": [asdict(r) for r in refs]}
    (folder / "index.json").write_text(json.dumps(meta))
    cache = FeatureCache(folder)
    last = cache.pose(refs[-1])
    assert np.array_equal(cache.gt(refs[0]), gt) and (last.x, last.y) == (500.0 * int(refs[-1].area[1:]), 0.0)
    return cache


def _logits(n: int, shape: tuple[int, int], columns: np.ndarray) -> torch.Tensor:
    """``n × 3 × H × W`` logits: +10 (predicted) on ``columns`` (a bool mask over W), −10 elsewhere."""
    out = torch.full((n, 3, *shape), -10.0)
    out[..., torch.from_numpy(columns)] = 10.0
    return out


class Fixed(StandIn):
    """A model whose logits are the same ``3 × H × W`` tensor for every frame, whatever it sees."""

    def __init__(self, config: Any, logits: torch.Tensor) -> None:
        self.config = config
        self.logits = logits

    def fuse(self, current: torch.Tensor, prior: torch.Tensor) -> SimpleNamespace:
        return SimpleNamespace(prior_next=current)

    def decode(self, features: torch.Tensor) -> torch.Tensor:
        return self.logits.expand(features.shape[0], *self.logits.shape).clone()


class Columns(Fixed):
    """A model that predicts every class on a fixed set of GT columns, whatever it sees."""

    def __init__(self, config: Any, columns: np.ndarray) -> None:
        super().__init__(config, _logits(1, config.gt_bev.shape, columns)[0])


class PriorSensitive(StandIn):
    """+NMP stand-in: the whole raster when the prior it fused held something, ``empty_columns`` when it was empty.

    ``p_t`` is 2 everywhere after a non-empty prior and 1 after an empty one (so the prior it writes is never
    empty); the decoder reads that value back.
    """

    def __init__(self, config: Any, empty_columns: np.ndarray) -> None:
        self.config = config
        self.empty_columns = empty_columns

    def fuse(self, current: torch.Tensor, prior: torch.Tensor) -> SimpleNamespace:
        seen = (prior.flatten(1).abs().amax(dim=1) > 0).float()
        return SimpleNamespace(prior_next=torch.ones_like(current) * (1.0 + seen)[:, None, None, None])

    def decode(self, features: torch.Tensor) -> torch.Tensor:
        shape = self.config.gt_bev.shape
        rows = [
            _logits(1, shape, np.ones(shape[1], dtype=bool) if float(f.max()) > 1.5 else self.empty_columns)[0]
            for f in features
        ]
        return torch.stack(rows)


def _first(width: int, share: float) -> np.ndarray:
    cols = np.zeros(width, dtype=bool)
    cols[: round(width * share)] = True
    return cols


def _assert_rows(rows: dict[str, dict[str, float]], expected: dict[str, float], where: str) -> None:
    wrong = [
        f"{m} {k} {rows[m][k]:g} (expected {v:g})"
        for m, v in expected.items()
        for k in CLASS_KEYS
        if rows[m][k] != pytest.approx(v, abs=1e-6)
    ]
    assert not wrong, f"{where}: " + "; ".join(wrong)


def test_every_method_is_scored_from_its_own_logits(tmp_path: Path) -> None:
    """GT is every cell of every class, so a method's IoU is the share of the raster it predicts.

    base predicts 10 % of it, the matched baseline 20 %, +NMP 40 % after an empty prior and all of it after a
    non-empty one.  Scored frames (traversals ≥ 1, four frames each): ``nmp_no_prior`` always reads an empty
    prior (40), ``nmp_intra`` an empty one on the first frame of each traversal only ((40 + 3·100) / 4 = 85),
    inter-trip ``nmp`` never (100).  Five different numbers: any two methods sharing logits shows.
    """
    config = tiny_config("nmp")
    width = config.gt_bev.width
    refs = _refs(areas=2, traversals=3, frames=4)
    gt = np.ones((3, *config.gt_bev.shape), dtype=bool)
    cache = _write_cache(tmp_path / "cache", config, refs, gt)
    models = SimpleNamespace(
        base=Columns(config, _first(width, 0.1)),
        baseline=Columns(config, _first(width, 0.2)),
        nmp=PriorSensitive(config, _first(width, 0.4)),
    )
    scored = {r.scene for r in refs if r.traversal > 0}
    out = evaluate_models(models, Dataset(), cache, refs, scored, progress=False)
    (result,) = out.values()

    assert set(result["methods"]) == set(METHODS)
    assert result["scored_frames"] == len([r for r in refs if r.scene in scored])
    expected = {"base": 10.0, "baseline": 20.0, "nmp_no_prior": 40.0, "nmp_intra": 85.0, "nmp": 100.0}
    _assert_rows(result["methods"], expected, "all scored frames")
    # The first drive: +NMP's prior holds only what the traversal wrote itself, as intra-trip's does.
    _assert_rows(result["first_drive"], {**expected, "nmp": 85.0}, "first drive")
    for t in ("1", "2"):
        _assert_rows(result["by_traversals"][t], expected, f"traversal {t}")
    assert result["gain"]["miou"] == pytest.approx(100.0 - 20.0)
    assert result["gain_over_stage1"]["miou"] == pytest.approx(100.0 - 10.0)
    assert result["gain_inter_over_intra"]["miou"] == pytest.approx(100.0 - 85.0)
    assert result["no_prior_vs_baseline"]["miou"] == pytest.approx(40.0 - 20.0)


def test_iou_counts_the_whole_raster_far_ahead_and_far_behind(tmp_path: Path) -> None:
    """On the 60 m × 30 m raster: GT everywhere except more than 15 m behind, predictions everywhere except more
    than 15 m ahead (the front and back swapped if the raster runs the other way: the same numbers).

    Right in the middle 30 m, wrong in both far thirds: IoU = 30 m / 60 m = 50 % on every class.  An IoU that
    scored only ``|x| < 15 m`` would say 100 %; ``range:near`` (``|x| < 15 m``) is 100 and ``range:far`` 0.
    """
    config = tiny_config("nmp", bev=BevSpec())
    height, width = config.gt_bev.shape
    assert (height, width) == (200, 400)  # 30 m × 60 m at 0.15 m
    # Column centres along the 60 m axis, from the raster's own extent (not from the code under test).
    x = -30.0 + (np.arange(width) + 0.5) * (60.0 / width)
    gt_columns, pred_columns = x > -15.0, x < 15.0
    assert (gt_columns & pred_columns).sum() == width // 2
    gt = np.zeros((3, height, width), dtype=bool)
    gt[..., gt_columns] = True
    refs = _refs(areas=1, traversals=2, frames=2)
    cache = _write_cache(tmp_path / "cache", config, refs, gt)
    models = SimpleNamespace(
        base=Columns(config, pred_columns), baseline=Columns(config, pred_columns), nmp=Columns(config, pred_columns)
    )
    scored = {r.scene for r in refs if r.traversal > 0}
    (result,) = evaluate_models(models, Dataset(), cache, refs, scored, progress=False).values()

    every = dict.fromkeys(METHODS, 50.0)
    _assert_rows(result["methods"], every, "all scored frames")
    _assert_rows(result["first_drive"], every, "first drive")
    _assert_rows(result["by_range"]["near"], dict.fromkeys(METHODS, 100.0), "range:near")
    _assert_rows(result["by_range"]["far"], dict.fromkeys(METHODS, 0.0), "range:far")


def _fixed_models(config: Any, logits: torch.Tensor) -> SimpleNamespace:
    return SimpleNamespace(base=Fixed(config, logits), baseline=Fixed(config, logits), nmp=Fixed(config, logits))


def _evaluate_everywhere_gt(
    tmp_path: Path, config: Any, logits: torch.Tensor, traversals: int = 2, **kwargs: Any
) -> dict[str, Any]:
    """``evaluate_models`` with GT every cell of every class, every method decoding ``logits``, later drives scored."""
    refs = _refs(areas=1, traversals=traversals, frames=2)
    gt = np.ones((3, *config.gt_bev.shape), dtype=bool)
    cache = _write_cache(tmp_path / "cache", config, refs, gt)
    scored = {r.scene for r in refs if r.traversal > 0}
    models = _fixed_models(config, logits)
    (result,) = evaluate_models(models, Dataset(), cache, refs, scored, progress=False, **kwargs).values()
    return result


def test_predictions_threshold_the_sigmoid_not_the_logits(tmp_path: Path) -> None:
    """Logit +0.3 (probability 0.574) on half the columns, −0.3 (0.426) elsewhere, GT everywhere.

    At threshold 0.5 the half is predicted: IoU 50; at 0.6 nothing is: IoU 0.  Thresholding the logits
    themselves would predict nothing at 0.5.
    """
    config = tiny_config("nmp")
    width = config.gt_bev.width
    logits = torch.full((3, *config.gt_bev.shape), -0.3)
    logits[..., : width // 2] = 0.3
    assert float(torch.sigmoid(torch.tensor(0.3))) == pytest.approx(0.574, abs=1e-3)
    half = _evaluate_everywhere_gt(tmp_path / "t05", config, logits, threshold=0.5)
    _assert_rows(half["methods"], dict.fromkeys(METHODS, 50.0), "threshold 0.5")
    none = _evaluate_everywhere_gt(tmp_path / "t06", config, logits, threshold=0.6)
    _assert_rows(none["methods"], dict.fromkeys(METHODS, 0.0), "threshold 0.6")


def test_each_class_is_scored_from_its_own_channel(tmp_path: Path) -> None:
    """Divider predicted on 10 % of the columns, crossing on 30 %, boundary on 60 %; GT everywhere.

    Per-class IoU 10 / 30 / 60 for every method, on the scored frames and on the first drive; classes read
    from the wrong channels would swap them.
    """
    config = tiny_config("nmp")
    width = config.gt_bev.width
    logits = torch.full((3, *config.gt_bev.shape), -10.0)
    for c, share in enumerate((0.1, 0.3, 0.6)):
        logits[c][:, torch.from_numpy(_first(width, share))] = 10.0
    result = _evaluate_everywhere_gt(tmp_path, config, logits)
    for group in ("methods", "first_drive"):
        for method in METHODS:
            row = result[group][method]
            got = (row["iou_divider"], row["iou_crossing"], row["iou_boundary"])
            assert got == pytest.approx((10.0, 30.0, 60.0)), f"{group} {method}: {got}"
            assert row["miou"] == pytest.approx(100.0 / 3)


def test_iou_counts_the_edge_rows(tmp_path: Path) -> None:
    """Predicted only on the first and the last row of the raster, GT everywhere: IoU = 2 rows / H rows.

    An IoU that left out the raster's border rows would say 0.
    """
    config = tiny_config("nmp")
    height = config.gt_bev.height
    logits = torch.full((3, *config.gt_bev.shape), -10.0)
    logits[:, [0, height - 1], :] = 10.0
    result = _evaluate_everywhere_gt(tmp_path, config, logits)
    every = dict.fromkeys(METHODS, 100.0 * 2 / height)
    _assert_rows(result["methods"], every, "all scored frames")
    _assert_rows(result["first_drive"], every, "first drive")


def test_band_prior_takes_frames_with_five_earlier_traversals(tmp_path: Path) -> None:
    """Six traversals of one area, two frames each, later ones scored: the ``0-30`` m band holds traversals
    1–5 (10 frames); its ``band_prior`` row (≥ 5 earlier traversals in the prior) traversal 5 only (2 frames)."""
    config = tiny_config("nmp")
    logits = torch.full((3, *config.gt_bev.shape), 10.0)
    result = _evaluate_everywhere_gt(tmp_path, config, logits, traversals=6, bands_m=(30.0,))
    assert set(result["by_band"]) == set(result["by_band_prior"]) == {"0-30"}
    assert {m: row["frames"] for m, row in result["by_band"]["0-30"].items()} == dict.fromkeys(METHODS, 10)
    assert {m: row["frames"] for m, row in result["by_band_prior"]["0-30"].items()} == dict.fromkeys(METHODS, 2)
