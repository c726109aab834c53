"""Learned grid positional embeddings ``PE_c`` / ``PE_p`` in the ego BEV frame (paper §3)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["PositionalEmbedding"]


class PositionalEmbedding(nn.Module):
    """A learnable ``C×H×W`` grid: one vector per BEV cell, i.e. per position relative to the ego car.

    It lets the fusion learn to trust current features near the car and the prior far away.
    ``PE_c`` (current) and ``PE_p`` (prior) are two instances.
    """

    def __init__(self, *, channels: int, height: int, width: int, init_std: float = 0.02) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(channels, height, width))
        self.init_std = init_std
        self._init_weights()

    def _init_weights(self) -> None:
        nn.init.trunc_normal_(self.weight, std=self.init_std)

    def forward(self) -> Tensor:
        """The embedding as ``1×C×H×W``, ready to broadcast over a batch.

        Channels-last in memory, the layout the fusion computes in: adding tensors of two layouts is slow on CPU.
        """
        return self.weight.unsqueeze(0).contiguous(memory_format=torch.channels_last)
