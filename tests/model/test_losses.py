from __future__ import annotations

import pytest
import torch

from nmp.model import MapLoss


def _target() -> torch.Tensor:
    target = torch.zeros(2, 3, 8, 8)
    target[:, :, 2:4] = 1
    return target


def test_confident_correct_predictions_cost_little_and_wrong_ones_much() -> None:
    loss, target = MapLoss(), _target()
    good = loss(20 * (2 * target - 1), target)
    bad = loss(-20 * (2 * target - 1), target)
    assert good < 1e-6 < 1.0 < bad


def test_positive_weight_and_focal_term() -> None:
    target, logits = _target(), torch.zeros(2, 3, 8, 8)
    plain = MapLoss(pos_weight=(1.0, 1.0, 1.0))(logits, target)
    weighted = MapLoss(pos_weight=(2.0, 2.0, 2.0))(logits, target)
    focal = MapLoss(pos_weight=(1.0, 1.0, 1.0), focal_gamma=2.0)(logits, target)
    assert weighted > plain > focal  # focal: (1/2)² down-weighting at q = 1/2
    torch.testing.assert_close(focal, plain / 4)


def test_valid_mask_and_gradient() -> None:
    target = _target()
    logits = torch.randn(2, 3, 8, 8, requires_grad=True)
    valid = torch.zeros(2, 8, 8, dtype=torch.bool)
    valid[:, :4] = True
    loss = MapLoss()(logits, target, valid)
    loss.backward()
    assert logits.grad[:, :, 4:].abs().sum() == 0 and logits.grad[:, :, :4].abs().sum() > 0
    with pytest.raises(ValueError, match="shape"):
        MapLoss()(logits, target[:, :2])
