"""``replay`` on a scene of a changing world: the summary scores the changed cells, as the change table does."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nmp.client.replay import ReplayOptions, replay_scene
from nmp.contract.scene import load_gt, load_scene
from nmp.evaluation import ChangedCellsAccumulator
from tests.client.conftest import FixedMap
from tests.support.auth import token

EXAMPLES = Path(__file__).parents[2] / "examples"


async def test_summary_scores_exactly_the_changed_cells(tmp_path, service, fixed_map_model: FixedMap) -> None:
    loaded = load_scene(EXAMPLES / "road-works" / "after" / "scene.json")
    _, http = await service()
    options = ReplayOptions(out_dir=tmp_path, token=token("vehicle-0", "write"), pictures=False, progress=False)
    summary = await replay_scene(loaded, fixed_map_model, http, options)

    want = ChangedCellsAccumulator()
    for k, frame in enumerate(loaded.scene.frames):
        pred = load_gt(tmp_path / "predictions" / f"{k:06d}.png")
        want.add(pred, load_gt(loaded.gt_path(frame)), load_gt(loaded.changed_path(frame)))
    got = summary["metrics_changed_cells"]
    np.testing.assert_equal(got, want.summary())  # NaN (a class with no union) equals NaN here
    assert got["cells"] > 1000
    # The fixed decoder draws a boundary 6 m to the right; the cone line is elsewhere: it misses the change.
    assert got["iou_boundary"] < 50 and np.isnan(got["iou_crossing"])


async def test_no_changed_cell_scores_on_a_scene_without_a_change(tmp_path, service, fixed_map_model) -> None:
    loaded = load_scene(EXAMPLES / "straight-road" / "scene.json")
    _, http = await service()
    options = ReplayOptions(out_dir=tmp_path, token=token("vehicle-0", "write"), pictures=False, progress=False)
    summary = await replay_scene(loaded, fixed_map_model, http, options)
    assert "metrics_changed_cells" not in summary and "metrics" in summary
