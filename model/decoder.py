"""``F_dec``: BEV features at the prior resolution → per-class logits on the ×2 finer GT raster."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from contract.scene import CLASSES
from model.layers import BasicBlock, ConvNormAct, LayerType, init_weights, prior_probability_bias

__all__ = ["MapDecoder"]


class MapDecoder(nn.Module):
    """Residual conv block at ``H×W``, then ×2 bilinear upsampling to the 0.15 m GT raster and a 1×1 head.

    Channels are reduced before upsampling so the work at ``2H×2W`` stays small.

    Args:
        in_channels: ``C`` of the BEV features.
        num_classes: output channels, in the order of ``contract.scene.CLASSES`` (divider, crossing, boundary).
        upsampled_channels: width at ``2H×2W``.
        foreground_prior: initial sigmoid output; map elements cover few cells, so start low.
    """

    def __init__(
        self,
        *,
        in_channels: int,
        num_classes: int = len(CLASSES),
        upsampled_channels: int = 16,
        foreground_prior: float = 0.05,
        norm_layer: LayerType = nn.BatchNorm2d,
        act_layer: LayerType = nn.ReLU,
    ) -> None:
        super().__init__()
        layers = {"norm_layer": norm_layer, "act_layer": act_layer}
        self.num_classes = num_classes
        self.block = BasicBlock(in_channels, **layers)
        self.reduce = ConvNormAct(in_channels, upsampled_channels, kernel_size=1, **layers)
        self.refine = ConvNormAct(upsampled_channels, upsampled_channels, **layers)
        self.head = nn.Conv2d(upsampled_channels, num_classes, 1)
        self.foreground_prior = foreground_prior
        self._init_weights()

    def _init_weights(self) -> None:
        self.apply(init_weights)
        nn.init.constant_(self.head.bias, prior_probability_bias(self.foreground_prior))

    def forward(self, features: Tensor) -> Tensor:
        """``B×C×H×W`` → ``B×num_classes×2H×2W`` logits (apply a sigmoid for probabilities)."""
        x = self.reduce(self.block(features))
        x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
        return self.head(self.refine(x))
