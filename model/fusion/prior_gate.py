"""A learned trust in the prior, per cell, from what the cameras see and what the map says.

::

    t = σ(Conv1×1(ReLU(Conv3×3([o, p_{t-1}, |o − p_{t-1}|]))))     B×1×H×W, in (0, 1)
    p_{t-1} ← t · p_{t-1} + (1 − t) · e                             e: the "no prior" state (0 without one)

The paper's fusion has no notion of change: its ConvGRU gates are sigmoids of *linear* functions of
``o'`` and ``p_{t-1}``, so "the map says crossing, the road shows none" is not something a gate can
compute in one step.  This gate sees the disagreement ``|o − p|`` through one non-linearity and can
set a stale cell of the map aside before C2P and the update read it, so the car sees the road it is
on.  It learns that only from training with maps that disagree (``stage2.stale_prior``).

It starts trusting everything (``t = σ(3) ≈ 0.95`` everywhere, the last layer's weights zero), so
a model with the gate begins where the paper's fusion is.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["PriorGate"]


class PriorGate(nn.Module):
    """``(o, p) → t``: how far to trust each cell of the prior (``B×1×H×W``, in ``(0, 1)``)."""

    def __init__(self, *, channels: int, hidden: int = 16, start: float = 3.0) -> None:
        super().__init__()
        self.features = nn.Conv2d(3 * channels, hidden, 3, padding=1)
        self.trust = nn.Conv2d(hidden, 1, 1)
        nn.init.zeros_(self.trust.weight)
        nn.init.constant_(self.trust.bias, start)

    def forward(self, current: Tensor, prior: Tensor) -> Tensor:
        x = torch.cat([current, prior, (current - prior).abs()], dim=1)
        return torch.sigmoid(self.trust(torch.relu(self.features(x))))
