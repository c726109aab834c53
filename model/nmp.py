"""The NMP model: base model (encoder ``F_enc`` + decoder ``F_dec``) with the prior fusion between them.

::

    images, calibration ──encode──► o ──fuse(o, p_{t-1})──► p_t ──decode──► logits (divider, crossing, boundary)
                                                            └──► written back to the global prior tiles

The baseline (``NMPConfig.preset("baseline")``) is the same base model with the fusion switched
off: it decodes ``o`` and reports ``prior_next = o`` (the replace update), so a client loop needs
no special case; whether to write that back is the client's choice (``config.uses_prior``).

With ``confidence`` the prior carries an evidence channel (``B×(C+1)×H×W``) and the output blends the
matched baseline's decoder (frozen, ``base_decoder``) with the model's own by that evidence
(:mod:`model.fusion.evidence`): where the prior holds nothing the logits are the matched baseline's.

Prior contract: ``prior`` is the local prior ``p_{t-1}`` read from the tiles (``B×P×H×W`` with
``P = prior_shape[0]``, zeros = empty prior).  The returned ``p_t`` is finite and bounded by
``PRIOR_LIMIT`` (the GRU keeps it in ``[−1, 1]``), so it survives the float16 tile format.
``fuse`` does not detach the prior; a
training loop detaches it between frames (paper §4).
"""

from __future__ import annotations

import json
from typing import Any, NamedTuple

import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from torch import Tensor, nn

from nmp.contract.geometry import BevSpec
from nmp.contract.scene import CLASSES
from nmp.model.decoder import MapDecoder
from nmp.model.encoders import BevEncoder, available_encoders, build_encoder, check_camera_inputs
from nmp.model.encoders.camera import ImageSize
from nmp.model.fusion import FusionMode, FusionOutput, PriorFusion
from nmp.model.fusion.evidence import blend_logits

__all__ = ["PRESETS", "NMPConfig", "NMPModel", "NMPOutput"]

PRESETS: dict[str, dict[str, Any]] = {
    "baseline": {"use_pe": False, "use_c2p": False, "fusion": "none"},
    "moving_average": {"use_pe": False, "use_c2p": False, "fusion": "moving_average"},
    "c2p": {"use_pe": False, "use_c2p": True, "fusion": "none"},
    "c2p_pe": {"use_pe": True, "use_c2p": True, "fusion": "none"},
    "gru": {"use_pe": False, "use_c2p": False, "fusion": "gru"},
    "c2p_gru": {"use_pe": False, "use_c2p": True, "fusion": "gru"},
    "nmp": {"use_pe": True, "use_c2p": True, "fusion": "gru"},
}
"""Named fusion ablations (paper Table 6, in its row order after the baseline): the switches of :class:`NMPConfig`."""


class NMPConfig(BaseModel):
    """Everything needed to rebuild an :class:`NMPModel`; stored in checkpoints as JSON.

    The defaults are the full NMP model (PE + C2P + ConvGRU) at CPU-friendly widths.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    encoder: str = Field("geometric", description="registered encoder name (model.encoders.available_encoders())")
    encoder_kwargs: dict[str, Any] = Field(default_factory=dict, description="keyword arguments of the encoder")
    channels: int = Field(64, ge=1, description="C: channels of the BEV features and of the prior tiles")
    bev: BevSpec = Field(default_factory=BevSpec, description="local BEV grid at the prior resolution")
    use_pe: bool = Field(True, description="learned positional embeddings PE_c, PE_p")
    use_c2p: bool = Field(True, description="current-to-prior window attention")
    fusion: FusionMode = Field("gru", description="prior update: ConvGRU, moving average, or none (p_t = o')")
    ma_alpha: float = Field(0.5, gt=0.0, le=1.0, description="weight of the current features in the moving average")
    c2p_dim: int = Field(64, ge=1, description="C2P projection width (paper: 256)")
    c2p_heads: int = Field(8, ge=1)
    c2p_window: int = Field(10, ge=1, description="C2P window side in cells (10 = 3 m at 0.3 m)")
    gru_separable: bool = Field(False, description="depthwise-separable 3×3 convolutions in the ConvGRU (cheaper)")
    empty_state: bool = Field(
        False,
        description="replace empty prior cells (all channels 0: never mapped, or no map) by a learned 'no prior' "
        "vector before the fusion, so a car without a map is in distribution (default off: older checkpoints)",
    )
    prior_gate: bool = Field(
        False,
        description="a learned per-cell trust in the prior from the disagreement of camera and map, so a road "
        "change can set the old map aside (beyond the paper; model.fusion.prior_gate)",
    )
    confidence: bool = Field(
        False,
        description="an evidence channel stored with the prior, and the output blended by it between the matched "
        "baseline's decoder (frozen) and the fusion's: without a prior the output is the baseline's (model.fusion."
        "evidence)",
    )
    evidence_step: float = Field(0.5, gt=0.0, le=1.0, description="evidence one observation adds (with confidence)")
    open_gate: bool = Field(
        False,
        description="blend weight 1 everywhere (with confidence): the capacity-matched control, every output "
        "through the fusion",
    )
    decoder_channels: int = Field(16, ge=1, description="decoder width at the GT resolution")
    gt_scale: int = Field(2, ge=1, description="GT cells per BEV cell along each axis (decoder upsampling)")

    @field_validator("encoder_kwargs")
    @classmethod
    def _json_kwargs(cls, kwargs: dict[str, Any]) -> dict[str, Any]:
        # Canonical JSON form (tuples → lists), so a config equals itself after a checkpoint round trip.
        try:
            return json.loads(json.dumps(kwargs))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"encoder_kwargs must be JSON-serialisable: {exc}") from None

    @model_validator(mode="after")
    def _consistent(self) -> NMPConfig:
        if self.encoder not in available_encoders():
            raise ValueError(f"unknown encoder {self.encoder!r}; available: {available_encoders()}")
        if self.c2p_dim % self.c2p_heads:
            raise ValueError(f"c2p_dim ({self.c2p_dim}) must be divisible by c2p_heads ({self.c2p_heads})")
        if self.use_pe and not (self.use_c2p or self.fusion == "gru"):
            raise ValueError("use_pe needs use_c2p or fusion='gru': positional embeddings only steer those")
        if self.open_gate and not self.confidence:
            raise ValueError("open_gate fixes the confidence blend: it needs confidence")
        return self

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> NMPConfig:
        """A named ablation from :data:`PRESETS`, with any other field overridden."""
        try:
            switches = PRESETS[name]
        except KeyError:
            raise ValueError(f"unknown preset {name!r}; available: {sorted(PRESETS)}") from None
        return cls(**{**switches, **overrides})

    @property
    def use_gru(self) -> bool:
        return self.fusion == "gru"

    @property
    def uses_prior(self) -> bool:
        """Whether the prior influences the output (False for the baseline)."""
        return self.use_c2p or self.fusion != "none"

    @property
    def evidence(self) -> bool:
        """Whether the prior carries the evidence channel (a model that reads a prior, with confidence)."""
        return self.confidence and self.uses_prior

    @property
    def gt_bev(self) -> BevSpec:
        """The decoder's output grid: the BEV footprint ``gt_scale``× finer (0.15 m for 0.3 m × 2 or 0.6 m × 4)."""
        return self.bev.scaled(self.gt_scale)


class NMPOutput(NamedTuple):
    logits: Tensor
    """``B×3×sH×sW`` logits of divider, crossing, boundary on the GT raster (``s = gt_scale``)."""
    prior_next: Tensor
    """``B×P×H×W`` updated local prior ``p_t`` to write back to the tiles (``P = prior_shape[0]``)."""
    current: Tensor
    """``B×C×H×W`` current BEV features ``o`` (kept for rebasing an upload on a newer tile)."""
    update_gate: Tensor | None = None
    """``B×C×H×W`` GRU update gate ``z_t`` or ``None``."""
    own_logits: Tensor | None = None
    """The fusion's own decoding of ``p_t`` before the confidence blend (``None`` without confidence): trained
    too, so the fusion learns to map even while the blend still leans on the baseline."""


class NMPModel(nn.Module):
    """Encoder → prior fusion → decoder, built from an :class:`NMPConfig`.

    Attributes:
        encoder: the BEV encoder ``F_enc`` (frozen by :meth:`freeze_base_encoder`).
        fusion: :class:`~model.fusion.PriorFusion` (parameter-free identity for the baseline).
        decoder: :class:`~model.decoder.MapDecoder` ``F_dec``.
    """

    def __init__(self, config: NMPConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config if config is not None else NMPConfig()
        self.encoder: BevEncoder = build_encoder(
            cfg.encoder, bev=cfg.bev, out_channels=cfg.channels, **cfg.encoder_kwargs
        )
        if self.encoder.out_channels != cfg.channels or self.encoder.bev != cfg.bev:
            raise ValueError(f"encoder {cfg.encoder!r} does not produce {cfg.channels} channels on {cfg.bev}")
        self.fusion = PriorFusion(
            channels=cfg.channels,
            height=cfg.bev.height,
            width=cfg.bev.width,
            use_pe=cfg.use_pe,
            use_c2p=cfg.use_c2p,
            update=cfg.fusion,
            ma_alpha=cfg.ma_alpha,
            c2p_dim=cfg.c2p_dim,
            c2p_heads=cfg.c2p_heads,
            c2p_window=cfg.c2p_window,
            gru_separable=cfg.gru_separable,
            empty_state=cfg.empty_state,
            prior_gate=cfg.prior_gate,
            evidence_step=cfg.evidence_step if cfg.evidence else None,
            open_gate=cfg.open_gate,
        )
        decoder = {
            "in_channels": cfg.channels,
            "num_classes": len(CLASSES),
            "upsampled_channels": cfg.decoder_channels,
            "scale": cfg.gt_scale,
        }
        self.decoder = MapDecoder(**decoder)
        # The matched baseline's decoder, frozen: what the output is where the prior holds nothing.
        self.base_decoder: MapDecoder | None = None
        if cfg.evidence:
            self.base_decoder = MapDecoder(**decoder).requires_grad_(False).eval()
        self._encoder_frozen = False

    @property
    def bev(self) -> BevSpec:
        return self.config.bev

    @property
    def feature_shape(self) -> tuple[int, int, int]:
        """``(C, H, W)`` of the current BEV features ``o`` of one frame."""
        return (self.config.channels, *self.config.bev.shape)

    @property
    def prior_shape(self) -> tuple[int, int, int]:
        """``(P, H, W)`` of one local prior: ``P = C`` features, plus the evidence channel with confidence."""
        return (self.fusion.prior_channels, *self.config.bev.shape)

    def empty_prior(self, batch_size: int = 1, *, device: torch.device | str | None = None) -> Tensor:
        """The empty local prior: ``B×C×H×W`` zeros."""
        return torch.zeros(batch_size, *self.prior_shape, device=device)

    def encode(
        self,
        images: Tensor,
        intrinsics: Tensor,
        sensor2ego: Tensor,
        *,
        image_size: ImageSize | None = None,
    ) -> Tensor:
        """Current BEV features ``o``: ``B×C×H×W``.

        Args:
            images: ``B×N×3×h×w`` float RGB in ``[0, 1]``.
            intrinsics: ``B×N×3×3`` in pixels of the original images of size ``image_size``.
            sensor2ego: ``B×N×4×4`` camera-to-ego (camera x right, y down, z forward; metres).
            image_size: original ``(width, height)`` (or ``B×N×2``); ``None`` = the size of ``images``.
        """
        check_camera_inputs(images, intrinsics, sensor2ego)
        # A frozen encoder needs no graph: nothing before it trains.
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self._encoder_frozen):
            return self.encoder(images, intrinsics, sensor2ego, image_size=image_size)

    def fuse(self, current: Tensor, prior: Tensor) -> FusionOutput:
        """Fuse ``o`` (``B×C×H×W``) with the local prior ``p_{t-1}`` (``B×P×H×W``, zeros = empty)."""
        return self.fusion(current, prior)

    def decode(self, features: Tensor) -> Tensor:
        """``B×C×H×W`` features → ``B×3×sH×sW`` logits (divider, crossing, boundary) of this model's decoder."""
        return self.decoder(features)

    def logits(self, current: Tensor, fused: FusionOutput) -> tuple[Tensor, Tensor | None]:
        """The output of one frame, and the fusion's own decoding before the blend (``None`` without confidence).

        With confidence the output is ``p_t`` decoded, blended with the baseline's decoding of ``o`` by the evidence.
        """
        if fused.weight is None or self.base_decoder is None:
            return self.decode(fused.prior_next), None
        own = self.decode(fused.prior_next[:, : self.config.channels])
        return blend_logits(self.base_decoder(current), own, fused.weight), own

    def step(self, current: Tensor, prior: Tensor | None = None) -> NMPOutput:
        """Fuse ``o`` with ``prior`` (``None`` = empty) and decode: what every frame loop runs."""
        if prior is None:
            prior = self.empty_prior(current.shape[0], device=current.device).to(current.dtype)
        fused = self.fuse(current, prior)
        logits, own = self.logits(current, fused)
        return NMPOutput(logits, fused.prior_next, current, fused.update_gate, own)

    def forward(
        self,
        images: Tensor,
        intrinsics: Tensor,
        sensor2ego: Tensor,
        prior: Tensor | None = None,
        *,
        image_size: ImageSize | None = None,
    ) -> NMPOutput:
        """One frame: encode, fuse with ``prior`` (``None`` = empty prior), decode ``p_t``."""
        return self.step(self.encode(images, intrinsics, sensor2ego, image_size=image_size), prior)

    @property
    def base_encoder_frozen(self) -> bool:
        return self._encoder_frozen

    def freeze_base_encoder(self) -> None:
        """Freeze everything before the BEV features (the encoder module) for fusion training (paper §4).

        Its parameters stop requiring gradients and it stays in eval mode (normalisation statistics
        fixed) even when the model is put in training mode.
        """
        self._encoder_frozen = True
        self.encoder.requires_grad_(False)
        self.encoder.eval()

    def train(self, mode: bool = True) -> NMPModel:
        super().train(mode)
        if self._encoder_frozen:
            self.encoder.eval()
        if self.base_decoder is not None:  # the baseline's, as trained: never updated, statistics included
            self.base_decoder.eval()
        return self
