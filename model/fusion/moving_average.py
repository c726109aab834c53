"""Moving-average fusion, the paper's simple baseline (§4.6): ``p_t = α·o + (1 − α)·p_{t-1}``."""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["MovingAverageFusion"]


class MovingAverageFusion(nn.Module):
    """Exponential moving average of BEV features; no parameters (``α`` is searched by hand).

    The paper's rule says nothing about the empty prior; blending with zeros would shrink a
    first observation to ``α·o``.  A cell whose prior is exactly zero in every channel (never
    written) therefore takes the current features as they are.

    Args:
        alpha: weight of the current observation, in ``(0, 1]``.
    """

    def __init__(self, alpha: float = 0.5) -> None:
        super().__init__()
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {alpha}")
        self.alpha = alpha

    def forward(self, current: Tensor, prior: Tensor) -> Tensor:
        """``B×C×H×W`` current ``o`` and prior ``p_{t-1}`` → ``B×C×H×W`` updated prior ``p_t``."""
        blended = self.alpha * current + (1.0 - self.alpha) * prior
        empty = (prior == 0).all(dim=1, keepdim=True)
        return torch.where(empty, current, blended)

    def extra_repr(self) -> str:
        return f"alpha={self.alpha}"
