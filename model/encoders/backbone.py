"""A small CNN image backbone for the camera encoders: CPU-fast at 128×352 input, stride 4 or 8."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nmp.model.layers import BasicBlock, ConvNormAct, LayerType, init_weights

__all__ = ["ImageBackbone"]

# ImageNet statistics: the usual input normalisation for an RGB backbone.
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


class ImageBackbone(nn.Module):
    """Three stages at strides 2, 4 and 8; at stride 4 the stride-8 stage is upsampled and merged in.

    Args:
        widths: channels of the stride-2, -4 and -8 stages.
        out_channels: channels of the output feature map.
        stride: 4 (finer, merges both stages) or 8 (cheaper).
    """

    def __init__(
        self,
        *,
        widths: Sequence[int] = (16, 32, 64),
        out_channels: int = 64,
        stride: int = 4,
        norm_layer: LayerType = nn.BatchNorm2d,
        act_layer: LayerType = nn.ReLU,
    ) -> None:
        super().__init__()
        if stride not in (4, 8):
            raise ValueError(f"stride must be 4 or 8, got {stride}")
        if len(widths) != 3:
            raise ValueError(f"widths must give three stages, got {widths}")
        w2, w4, w8 = widths
        layers = {"norm_layer": norm_layer, "act_layer": act_layer}
        self.stride = stride
        self.out_channels = out_channels
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)
        self.stem = ConvNormAct(3, w2, stride=2, **layers)
        self.stage4 = nn.Sequential(ConvNormAct(w2, w4, stride=2, **layers), BasicBlock(w4, **layers))
        self.stage8 = nn.Sequential(ConvNormAct(w4, w8, stride=2, **layers), BasicBlock(w8, **layers))
        self.neck = ConvNormAct(w4 + w8 if stride == 4 else w8, out_channels, **layers)
        self.apply(init_weights)

    def forward(self, images: Tensor) -> Tensor:
        """``B×3×h×w`` RGB in ``[0, 1]`` → ``B×out_channels×⌈h/stride⌉×⌈w/stride⌉``."""
        x4 = self.stage4(self.stem((images - self.mean) / self.std))
        x8 = self.stage8(x4)
        if self.stride == 8:
            return self.neck(x8)
        up = F.interpolate(x8, size=x4.shape[-2:], mode="bilinear", align_corners=False)
        return self.neck(torch.cat([x4, up], dim=1))
