"""Current-to-prior (C2P) cross-attention in non-overlapping windows (paper §3, Swin-style).

Within each ``window × window`` patch of the BEV grid (10×10 cells = 3 m × 3 m at 0.3 m), every
current cell is a query over the prior cells of the same patch.  Positional embeddings, when
given, are added to the queries' and keys' inputs only (DETR-style), never to the values, so
they steer *where to look* but nothing ego-relative ends up in the features written to the map.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from einops import rearrange, repeat
from torch import Tensor, nn

from nmp.model.layers import LayerType, init_weights

__all__ = ["C2PAttention"]


class C2PAttention(nn.Module):
    """Windowed cross-attention from current BEV features to prior BEV features.

    ``o' = o + Linear(MultiHeadAttention(q = LN(o) + PE_c, k = LN(p) + PE_p, v = LN(p)))``, per window.

    Args:
        channels: ``C`` of the BEV features.
        dim: width of the query/key/value projections (paper: 256).
        num_heads: attention heads; must divide ``dim``.
        window: window side in cells; ``H`` and ``W`` need not be multiples (zero padding, masked keys).
    """

    def __init__(
        self,
        *,
        channels: int,
        dim: int = 64,
        num_heads: int = 8,
        window: int = 10,
        qkv_bias: bool = True,
        norm_layer: LayerType = nn.LayerNorm,
    ) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim ({dim}) must be divisible by num_heads ({num_heads})")
        if window < 1:
            raise ValueError(f"window must be positive, got {window}")
        self.dim, self.num_heads, self.window = dim, num_heads, window
        self.norm_current = norm_layer(channels)
        self.norm_prior = norm_layer(channels)
        self.to_q = nn.Linear(channels, dim, bias=qkv_bias)
        self.to_k = nn.Linear(channels, dim, bias=qkv_bias)
        self.to_v = nn.Linear(channels, dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, channels)
        self.apply(init_weights)

    def _windows(self, x: Tensor) -> Tensor:
        """``B×Hp×Wp×D → (B·nh·nw)×(window²)×D``."""
        return rearrange(x, "b (nh wh) (nw ww) d -> (b nh nw) (wh ww) d", wh=self.window, ww=self.window)

    def forward(
        self,
        current: Tensor,
        prior: Tensor,
        *,
        pos_current: Tensor | None = None,
        pos_prior: Tensor | None = None,
    ) -> Tensor:
        """Refine current features with the prior of the same window.

        Args:
            current: ``B×C×H×W`` current BEV features ``o``.
            prior: ``B×C×H×W`` local prior ``p_{t-1}``.
            pos_current, pos_prior: optional ``1×C×H×W`` (or ``B×C×H×W``) positional embeddings.

        Returns:
            ``B×C×H×W`` refined features ``o'`` (residual on ``current``).
        """
        b, c, h, w = current.shape
        pad_h, pad_w = -h % self.window, -w % self.window

        # Norms and projections act per cell, so they run on the whole grid in B×H×W×C layout (a free
        # view of a channels-last tensor); only q, k, v are cut into windows.
        def cells(x: Tensor | None) -> Tensor | float:
            return 0.0 if x is None else x.permute(0, 2, 3, 1)

        q_in = self.norm_current(cells(current)) + cells(pos_current)
        v_in = self.norm_prior(cells(prior))
        k_in = v_in + cells(pos_prior)

        def windows(t: Tensor) -> Tensor:
            t = t.expand(b, -1, -1, -1)
            t = F.pad(t, (0, 0, 0, pad_w, 0, pad_h)) if pad_h or pad_w else t
            return rearrange(self._windows(t), "n t (heads d) -> n heads t d", heads=self.num_heads)

        q, k, v = (windows(t) for t in (self.to_q(q_in), self.to_k(k_in), self.to_v(v_in)))
        mask = None
        if pad_h or pad_w:  # padded prior cells must not be attended to
            real = F.pad(current.new_ones(1, h, w, 1, dtype=torch.bool), (0, 0, 0, pad_w, 0, pad_h), value=False)
            mask = repeat(self._windows(real), "n t 1 -> (b n) 1 1 t", b=b)
        # Plain matmul attention: for windows of a few dozen tokens it is faster on CPU than the fused
        # flash kernel of F.scaled_dot_product_attention (same arithmetic, ≤ 1e-6 apart).
        scores = torch.matmul(q, k.transpose(-1, -2)).mul_(q.shape[-1] ** -0.5)
        if mask is not None:
            scores = scores.masked_fill_(~mask, float("-inf"))
        out = torch.matmul(scores.softmax(dim=-1), v)
        out = self.proj(rearrange(out, "n heads t d -> n t (heads d)"))
        out = rearrange(
            out,
            "(b nh nw) (wh ww) c -> b c (nh wh) (nw ww)",
            b=b,
            nh=(h + pad_h) // self.window,
            wh=self.window,
            ww=self.window,
        )
        return current + out[..., :h, :w]
