"""A model stand-in's frame step from its own ``fuse`` and ``decode``: what the evaluation loops call.

A test's stand-in defines ``config``, ``fuse(current, prior)`` (returning ``prior_next``) and ``decode(features)``;
this gives it ``prior_shape`` and ``step`` as :class:`nmp.model.NMPModel` has them (without the evidence channel).
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import torch


class StandIn:
    config: Any

    @property
    def prior_shape(self) -> tuple[int, ...]:
        return (self.config.channels, *self.config.bev.shape)

    def step(self, current: torch.Tensor, prior: torch.Tensor | None = None) -> SimpleNamespace:
        fused = self.fuse(current, torch.zeros_like(current) if prior is None else prior)  # type: ignore[attr-defined]
        return SimpleNamespace(logits=self.decode(fused.prior_next), prior_next=fused.prior_next)  # type: ignore[attr-defined]
