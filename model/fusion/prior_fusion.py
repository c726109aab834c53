"""``F_fuse``: the NMP fusion stage between encoder and decoder, with every part switchable.

::

    o ──(+PE_c)──► C2P attention ◄──(+PE_p)── p_{t-1}        (use_c2p; PE only with use_pe)
                        │ o'
                        ▼
    update:  "gru"             p_t = ConvGRU(o', p_{t-1})   (PE on the gates with use_pe)
             "moving_average"  p_t = α·o' + (1 − α)·p_{t-1}
             "none"            p_t = o'                     (replace, as the tile write-back does)

``prior_gate``: a learned per-cell trust ``t`` in ``p_{t-1}`` from ``o``, ``p_{t-1}`` and their
disagreement (:class:`PriorGate`): ``p_{t-1} ← t·p_{t-1} + (1 − t)·e``, before C2P and the update.
So a cell the road contradicts can be set aside, as after a road change (beyond the paper).

``empty_state``: cells of ``p_{t-1}`` that hold nothing (all ``C`` channels exactly 0: never mapped,
or no map at all during an outage) are replaced by one learned vector ``e`` before C2P and the
update.  A zero prior is otherwise ambiguous (a GRU state of 0 is also "features near 0") and, after
training on full priors, out of distribution: the car without a map would do worse than the base
model.  With ``e`` the fusion can tell "no prior here" apart and learn to pass ``o`` through.

``evidence_step``: the prior carries one more channel, the evidence ``e`` of each cell
(:mod:`model.fusion.evidence`); the fusion reads and updates it, and returns the blend weight ``g``
with which the model mixes the matched baseline's decoding with its own.  ``open_gate`` fixes ``g = 1``
(the capacity-matched control: the same network, every output through the fusion).

With nothing switched on this is the identity (``p_t = o' = o``): the baseline base model.
``p_t`` is what gets decoded and written back to the float16 tiles, so it is clamped to
``±PRIOR_LIMIT`` (a no-op for the GRU, whose state stays in ``[−1, 1]`` from an empty start).
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import torch
from torch import Tensor, nn

from nmp.model.fusion.c2p import C2PAttention
from nmp.model.fusion.convgru import ConvGRU
from nmp.model.fusion.evidence import next_evidence, split_prior
from nmp.model.fusion.moving_average import MovingAverageFusion
from nmp.model.fusion.positional import PositionalEmbedding
from nmp.model.fusion.prior_gate import PriorGate

__all__ = ["PRIOR_LIMIT", "FusionMode", "FusionOutput", "PriorFusion"]

FusionMode = Literal["gru", "moving_average", "none"]

PRIOR_LIMIT = 1.0e4
"""Bound on ``|p_t|``: finite and far inside float16's ±65504 (tiles are stored as float16)."""


class FusionOutput(NamedTuple):
    prior_next: Tensor
    """``B×C×H×W`` updated local prior ``p_t``: decoded, and written back to the tiles."""
    refined: Tensor
    """``B×C×H×W`` refined current features ``o'`` (``= o`` without C2P)."""
    update_gate: Tensor | None
    """``B×C×H×W`` GRU update gate ``z_t`` (``None`` unless the update is ``"gru"``)."""
    trust: Tensor | None = None
    """``B×1×H×W`` the prior gate's trust ``t`` in each prior cell (``None`` without ``prior_gate``)."""
    weight: Tensor | None = None
    """``B×1×H×W`` blend weight ``g`` of the fusion's decoding against the baseline's (``None`` without evidence)."""


class PriorFusion(nn.Module):
    """Fuse current BEV features ``o`` with the local prior ``p_{t-1}`` into ``p_t``.

    Args:
        channels, height, width: shape ``C×H×W`` of the BEV features (the PEs are tied to it).
        use_pe: learned positional embeddings ``PE_c``, ``PE_p`` (needs C2P or the GRU to act on).
        use_c2p: current-to-prior window attention before the update.
        update: how ``p_t`` is formed from ``o'`` and ``p_{t-1}`` (see module docstring).
        ma_alpha: ``α`` of the moving average.
        c2p_dim, c2p_heads, c2p_window: see :class:`C2PAttention`.
        gru_separable: depthwise-separable ConvGRU convolutions (see :class:`ConvGRU`).
        empty_state: a learned vector for empty prior cells (see module docstring).
        prior_gate: a learned per-cell trust in the prior (see module docstring).
        evidence_step: ``κ``, the evidence one observation adds; ``None``: the prior has no evidence channel.
        open_gate: blend weight ``g = 1`` everywhere (needs ``evidence_step``).
    """

    def __init__(
        self,
        *,
        channels: int,
        height: int,
        width: int,
        use_pe: bool = True,
        use_c2p: bool = True,
        update: FusionMode = "gru",
        ma_alpha: float = 0.5,
        c2p_dim: int = 64,
        c2p_heads: int = 8,
        c2p_window: int = 10,
        gru_separable: bool = False,
        empty_state: bool = False,
        prior_gate: bool = False,
        evidence_step: float | None = None,
        open_gate: bool = False,
    ) -> None:
        super().__init__()
        if evidence_step is not None and not 0.0 < evidence_step <= 1.0:
            raise ValueError(f"evidence_step must be in (0, 1], got {evidence_step}")
        if open_gate and evidence_step is None:
            raise ValueError("open_gate sets the blend weight of the evidence channel: it needs evidence_step")
        if update not in ("gru", "moving_average", "none"):
            raise ValueError(f"update must be 'gru', 'moving_average' or 'none', got {update!r}")
        if use_pe and not (use_c2p or update == "gru"):
            raise ValueError("use_pe needs use_c2p or the 'gru' update: positional embeddings only steer those")
        self.update = update
        self.channels = channels
        grid = {"channels": channels, "height": height, "width": width}
        self.pe_current = PositionalEmbedding(**grid) if use_pe else None
        self.pe_prior = PositionalEmbedding(**grid) if use_pe else None
        self.c2p = (
            C2PAttention(channels=channels, dim=c2p_dim, num_heads=c2p_heads, window=c2p_window) if use_c2p else None
        )
        self.gru = ConvGRU(channels=channels, separable=gru_separable) if update == "gru" else None
        self.moving_average = MovingAverageFusion(ma_alpha) if update == "moving_average" else None
        uses_prior = use_c2p or update != "none"
        # Small: the GRU keeps p in [-1, 1], and e should start near "nothing" and move only as it learns to.
        self.empty = nn.Parameter(torch.zeros(1, channels, 1, 1)) if empty_state and uses_prior else None
        # Like e, the gate is off where nothing reads the prior (the matched baseline of a gated model).
        self.gate = PriorGate(channels=channels) if prior_gate and uses_prior else None
        self.evidence_step = evidence_step if uses_prior else None
        self.open_gate = open_gate

    @property
    def prior_channels(self) -> int:
        """Channels of one prior cell: the features, and the evidence when the prior carries it."""
        return self.channels + (self.evidence_step is not None)

    def forward(self, current: Tensor, prior: Tensor) -> FusionOutput:
        """``B×C×H×W`` current ``o`` and local prior ``p_{t-1}`` (zeros = empty) → :class:`FusionOutput`.

        With an evidence channel the prior is ``B×(C+1)×H×W`` and so is the returned ``p_t``.
        """
        want = (current.shape[0], self.prior_channels, *current.shape[2:])
        if current.shape[1] != self.channels or tuple(prior.shape) != want:
            got = tuple(prior.shape)
            raise ValueError(f"prior must have shape {want} for current features {tuple(current.shape)}, got {got}")
        evidence = None
        if self.evidence_step is not None:
            prior, evidence = split_prior(prior)
        if self.empty is not None:
            # with evidence, "nothing here" is what the evidence says; without, a cell of all-zero features
            empty = (evidence == 0) if evidence is not None else (prior == 0).all(dim=1, keepdim=True)
            prior = torch.where(empty, self.empty.to(prior.dtype), prior)
        trust = None
        if self.gate is not None:
            trust = self.gate(current, prior)
            unmapped = torch.zeros_like(prior) if self.empty is None else self.empty.to(prior.dtype).expand_as(prior)
            prior = trust * prior + (1 - trust) * unmapped
        # One layout for every part (channels-last: the convolutions' fast one, and a free B×H×W×C view for C2P).
        current, prior = (x.contiguous(memory_format=torch.channels_last) for x in (current, prior))
        pos_c = None if self.pe_current is None else self.pe_current()
        pos_p = None if self.pe_prior is None else self.pe_prior()
        refined = current if self.c2p is None else self.c2p(current, prior, pos_current=pos_c, pos_prior=pos_p)
        gate = None
        if self.gru is not None:
            prior_next, gate = self.gru(refined, prior, pos_x=pos_c, pos_h=pos_p)
        elif self.moving_average is not None:
            prior_next = self.moving_average(refined, prior)
        else:
            prior_next = refined
        # Contiguous NCHW out, whatever layout the parts computed in: callers hand p_t to numpy and the tiles.
        prior_next = prior_next.clamp(-PRIOR_LIMIT, PRIOR_LIMIT)
        weight = None
        if evidence is not None:
            weight = torch.ones_like(evidence) if self.open_gate else evidence * (1.0 if trust is None else trust)
            prior_next = torch.cat([prior_next, next_evidence(evidence, trust, self.evidence_step)], dim=1)
        return FusionOutput(prior_next.contiguous(), refined, gate, trust, weight)
