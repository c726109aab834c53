"""The checkpoints in model/checkpoints/ (written by ``make paper``): trained, loadable, small, documented."""

from __future__ import annotations

import pytest
import torch

from nmp.model import default_model, load_checkpoint
from nmp.model.checkpoints import CHECKPOINT_DIR, DEFAULT_CHECKPOINT
from nmp.model.testing import random_frame

SHIPPED = sorted(CHECKPOINT_DIR.glob("*.pt"))
MAX_BYTES = 20 * 2**20  # the size budget: at most 20 MB each


def test_the_default_checkpoint_ships_and_is_what_default_model_loads() -> None:
    assert DEFAULT_CHECKPOINT in SHIPPED
    loaded = default_model()
    assert loaded.meta.trained and loaded.config.uses_prior  # the client runs base + NMP by default


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_each_checkpoint_is_trained_small_and_runs(path) -> None:
    assert path.stat().st_size <= MAX_BYTES
    model, config, meta = load_checkpoint(path)
    assert meta.trained and meta.description
    gt_h, gt_w = config.gt_bev.shape
    images, intrinsics, sensor2ego = random_frame(1, image_hw=(64, 176), original_size=(352, 128))
    with torch.inference_mode():
        out = model(images, intrinsics, sensor2ego, image_size=(352, 128))
    assert out.logits.shape == (1, 3, gt_h, gt_w) and torch.isfinite(out.logits).all()


def test_the_model_card_names_every_checkpoint() -> None:
    card = (CHECKPOINT_DIR / "MODEL_CARD.md").read_text()
    for path in SHIPPED:
        assert f"`{path.name}`" in card
    assert "mIoU" in card and "make paper" in card
