"""``F_dec``: BEV features at the prior resolution → per-class logits on the ``scale``× finer GT raster."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nmp.contract.scene import CLASSES
from nmp.model.layers import BasicBlock, ConvNormAct, LayerType, init_weights, prior_probability_bias

__all__ = ["MapDecoder"]


class MapDecoder(nn.Module):
    """Residual conv block at ``H×W``, a learned ×``scale`` upsampling to the GT raster, a 1×1 head.

    The upsampling is a 1×1 conv to ``upsampled_channels·scale²`` channels and a pixel shuffle
    (sub-pixel convolution): each BEV cell says where inside it a thin divider runs, which a
    bilinear upsampling could not.  Channels are reduced first so the work at ``sH×sW`` stays small.

    Args:
        in_channels: ``C`` of the BEV features.
        num_classes: output channels, in the order of ``contract.scene.CLASSES`` (divider, crossing, boundary).
        upsampled_channels: width at ``sH×sW``.
        scale: ``s``, how many GT cells a BEV cell spans along each axis.
        foreground_prior: initial sigmoid output; map elements cover few cells, so start low.
    """

    def __init__(
        self,
        *,
        in_channels: int,
        num_classes: int = len(CLASSES),
        upsampled_channels: int = 16,
        scale: int = 2,
        foreground_prior: float = 0.05,
        norm_layer: LayerType = nn.BatchNorm2d,
        act_layer: LayerType = nn.ReLU,
    ) -> None:
        super().__init__()
        layers = {"norm_layer": norm_layer, "act_layer": act_layer}
        if scale < 1:
            raise ValueError(f"scale must be positive, got {scale}")
        self.num_classes, self.scale = num_classes, scale
        self.block = BasicBlock(in_channels, **layers)
        self.reduce = ConvNormAct(in_channels, upsampled_channels * scale**2, kernel_size=1, **layers)
        self.refine = ConvNormAct(upsampled_channels, upsampled_channels, **layers)
        self.head = nn.Conv2d(upsampled_channels, num_classes, 1)
        self.foreground_prior = foreground_prior
        self._init_weights()

    def _init_weights(self) -> None:
        self.apply(init_weights)
        nn.init.constant_(self.head.bias, prior_probability_bias(self.foreground_prior))

    def forward(self, features: Tensor) -> Tensor:
        """``B×C×H×W`` → ``B×num_classes×sH×sW`` logits (apply a sigmoid for probabilities)."""
        # channels-last: oneDNN's convolutions are faster in that layout on CPU, whatever layout comes in.
        features = features.contiguous(memory_format=torch.channels_last)
        x = F.pixel_shuffle(self.reduce(self.block(features)), self.scale)
        return self.head(self.refine(x))
