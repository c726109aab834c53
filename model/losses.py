"""Segmentation loss for the three map classes: class-weighted binary cross-entropy, optionally focal."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nmp.contract.scene import CLASSES

__all__ = ["MapLoss"]


class MapLoss(nn.Module):
    """Per-class binary cross-entropy on the GT raster (classes overlap, so not a softmax).

    ``loss = mean over pixels of Σ_k w_k · [−π_k·y·(1−q)^γ·log q − (1−y)·q^γ·log(1−q)]`` with ``q = σ(logit)``.

    Args:
        pos_weight: ``π_k``, weight of the positives per class: thin map elements cover few pixels
            (2.13 is HDMapNet's choice).
        class_weight: ``w_k``, weight of each class in the sum (default 1 each).
        focal_gamma: ``γ``; 0 is plain BCE, 2 the usual focal loss.
    """

    def __init__(
        self,
        *,
        pos_weight: Sequence[float] = (2.13,) * len(CLASSES),
        class_weight: Sequence[float] | None = None,
        focal_gamma: float = 0.0,
    ) -> None:
        super().__init__()
        k = len(pos_weight)
        class_weight = (1.0,) * k if class_weight is None else class_weight
        if len(class_weight) != k:
            raise ValueError(f"pos_weight and class_weight need one value per class, got {k} and {len(class_weight)}")
        if focal_gamma < 0:
            raise ValueError(f"focal_gamma must be >= 0, got {focal_gamma}")
        self.register_buffer("pos_weight", torch.tensor(pos_weight, dtype=torch.float32).view(1, k, 1, 1))
        self.register_buffer("class_weight", torch.tensor(class_weight, dtype=torch.float32).view(1, k, 1, 1))
        self.focal_gamma = focal_gamma

    def forward(self, logits: Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
        """Scalar loss.

        Args:
            logits: ``B×K×H×W`` decoder output.
            target: ``B×K×H×W`` in ``{0, 1}`` (bool or float).
            valid: optional ``B×H×W`` bool, pixels that count (e.g. inside the labelled area).
        """
        if target.shape != logits.shape:
            raise ValueError(f"target must have the logits' shape {tuple(logits.shape)}, got {tuple(target.shape)}")
        y = target.to(logits.dtype)
        # log σ(x) and log(1 − σ(x)) = log σ(−x), both stable for large |x|.
        pos_term = -self.pos_weight * y * F.logsigmoid(logits)
        neg_term = -(1.0 - y) * F.logsigmoid(-logits)
        if self.focal_gamma:
            q = torch.sigmoid(logits)
            pos_term = pos_term * (1.0 - q).pow(self.focal_gamma)
            neg_term = neg_term * q.pow(self.focal_gamma)
        per_pixel = ((pos_term + neg_term) * self.class_weight).sum(dim=1)  # B×H×W
        if valid is None:
            return per_pixel.mean()
        weight = valid.to(per_pixel.dtype)
        return (per_pixel * weight).sum() / weight.sum().clamp(min=1.0)
