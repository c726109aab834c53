"""How much the prior knows, per cell: an evidence channel stored with the prior, and the blend it drives.

::

    tile cell = [p (C feature channels), e (evidence, in [0, 1])]      e = 0: nothing observed here
    g   = e_{t-1} · t                    (t: the prior gate's trust, 1 without a gate; g ≡ 1 with an open gate)
    e_t = κ + (1 − κ) · t · e_{t-1}      (every cell the frame sees; κ = evidence_step)
    logits = (1 − g) · D_base(o) + g · D(p_t)       (g upsampled to the GT raster)

``D_base`` is the matched baseline's decoder, frozen, so where the prior holds nothing (``e = 0``: never
mapped, a first drive, an outage) the output *is* the matched baseline's, by construction.  Evidence
grows with every observation and saturates at 1; where the cameras contradict the prior (the gate's
trust ``t`` falls), the old evidence is discarded with it, and the cell starts again from one
observation, so a changed road falls back to the baseline's view instead of the stale map's.

The evidence channel is a channel of the tile like any other: stored in the same Zarr chunk, sent in
the same deltas, rebased with the features.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["blend_logits", "next_evidence", "split_prior"]


def split_prior(prior: Tensor) -> tuple[Tensor, Tensor]:
    """``B×(C+1)×H×W`` → features ``B×C×H×W`` and evidence ``B×1×H×W`` (clamped to [0, 1]: tiles are data)."""
    return prior[:, :-1], prior[:, -1:].clamp(0.0, 1.0)


def next_evidence(evidence: Tensor, trust: Tensor | None, step: float) -> Tensor:
    """``e_t`` after one observation of every cell: ``κ + (1 − κ) · t · e_{t-1}``."""
    kept = evidence if trust is None else trust * evidence
    return step + (1.0 - step) * kept


def blend_logits(base: Tensor, fused: Tensor, weight: Tensor) -> Tensor:
    """``(1 − g) · base + g · fused`` with ``g`` (``B×1×H×W``) upsampled to the logits' raster.

    Bilinear upsampling keeps ``g = 0`` exactly 0 inside an unmapped region, so the baseline's logits pass
    through unchanged there; at the region's edge the two views are blended over one cell.
    """
    if weight.shape[-2:] != base.shape[-2:]:
        weight = F.interpolate(weight, size=base.shape[-2:], mode="bilinear", align_corners=False)
    return torch.lerp(base, fused, weight.to(base.dtype))
