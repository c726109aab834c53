"""Convolutional GRU that writes the current observation into the prior (paper §3, Eq. 2).

    z_t = σ(Conv([p_{t-1}, o'], w_z))          update gate: how much of the new observation to take
    r_t = σ(Conv([p_{t-1}, o'], w_r))          reset gate
    p̃_t = tanh(Conv([r_t ⊙ p_{t-1}, o'], w_h)) candidate
    p_t = (1 − z_t) ⊙ p_{t-1} + z_t ⊙ p̃_t

``separable=True`` factorises each 3×3 convolution into a depthwise 3×3 and a pointwise 1×1
(MobileNet-style): the same receptive field at about a sixth of the multiply-adds for C = 64,
which is what keeps the fusion a small fraction of a CPU-sized base model (benchmarks/model_latency.py).

Bounded state: ``p̃_t ∈ (−1, 1)`` and ``p_t`` is a convex blend, so ``|p_t| ≤ max(|p_{t-1}|, 1)``;
starting from the empty prior (zeros) the prior stays in ``[−1, 1]``, well inside float16 tiles.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nmp.model.layers import init_weights

__all__ = ["ConvGRU", "ConvGRUOutput"]


class ConvGRUOutput(NamedTuple):
    hidden: Tensor
    """``B×C×H×W`` updated prior ``p_t``."""
    update_gate: Tensor
    """``B×C×H×W`` ``z_t`` in ``(0, 1)``: 0 keeps the prior, 1 takes the candidate (for visualisation)."""


def _gate_conv(in_channels: int, out_channels: int, kernel_size: int, separable: bool) -> nn.Module:
    if not separable:
        return nn.Conv2d(in_channels, out_channels, kernel_size, padding=kernel_size // 2)
    return nn.Sequential(
        nn.Conv2d(in_channels, in_channels, kernel_size, padding=kernel_size // 2, groups=in_channels, bias=False),
        nn.Conv2d(in_channels, out_channels, 1),
    )


class ConvGRU(nn.Module):
    """ConvGRU cell with hidden state = prior ``p_{t-1}`` and input = refined current features ``o'``.

    Args:
        channels: ``C`` of both the input and the hidden state.
        kernel_size: side of the gate and candidate convolutions (paper: 3).
        separable: depthwise ``k×k`` + pointwise ``1×1`` instead of full ``k×k`` convolutions.
    """

    def __init__(self, *, channels: int, kernel_size: int = 3, separable: bool = False) -> None:
        super().__init__()
        self.conv_z = _gate_conv(2 * channels, channels, kernel_size, separable)
        self.conv_r = _gate_conv(2 * channels, channels, kernel_size, separable)
        self.conv_h = _gate_conv(2 * channels, channels, kernel_size, separable)
        self._init_weights()

    def _init_weights(self) -> None:
        self.apply(init_weights)
        for gate in (self.conv_z, self.conv_r, self.conv_h):  # gates are sigmoid/tanh, not ReLU
            for conv in gate.modules():
                if isinstance(conv, nn.Conv2d) and conv.groups == 1:
                    nn.init.xavier_uniform_(conv.weight)

    def forward(
        self,
        x: Tensor,
        h: Tensor,
        *,
        pos_x: Tensor | None = None,
        pos_h: Tensor | None = None,
    ) -> ConvGRUOutput:
        """One update.

        Args:
            x: ``B×C×H×W`` input, the refined current features ``o'``.
            h: ``B×C×H×W`` hidden state, the local prior ``p_{t-1}``.
            pos_x, pos_h: optional positional embeddings (``1×C×H×W``) added to the *gate* inputs only:
                they let ``z_t``/``r_t`` depend on the distance to the car, while the blended values
                (and hence the map written back) stay free of ego-relative terms.

        Returns:
            :class:`ConvGRUOutput` with ``p_t`` and ``z_t``.
        """
        # channels-last: oneDNN's depthwise and 1×1 convolutions run 2–3× faster on CPU in that layout.
        h, x = h.contiguous(memory_format=torch.channels_last), x.contiguous(memory_format=torch.channels_last)
        gate_in = torch.cat([h if pos_h is None else h + pos_h, x if pos_x is None else x + pos_x], dim=1)
        if isinstance(self.conv_z, nn.Conv2d):
            # Both gates read the same input: one convolution with their weights stacked is the same
            # arithmetic in one pass over the input (cheaper on CPU than two).
            weight = torch.cat([self.conv_z.weight, self.conv_r.weight])
            bias = torch.cat([self.conv_z.bias, self.conv_r.bias])
            z, r = torch.sigmoid(F.conv2d(gate_in, weight, bias, padding=self.conv_z.padding)).chunk(2, dim=1)
        else:
            z = torch.sigmoid(self.conv_z(gate_in))
            r = torch.sigmoid(self.conv_r(gate_in))
        candidate = torch.tanh(self.conv_h(torch.cat([r * h, x], dim=1)))
        return ConvGRUOutput(hidden=(1 - z) * h + z * candidate, update_gate=z)
