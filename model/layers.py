"""Small building blocks shared by the image backbone, the BEV heads and the decoder."""

from __future__ import annotations

import math

from torch import Tensor, nn

__all__ = ["BasicBlock", "ConvNormAct", "LayerType", "init_weights", "prior_probability_bias"]

LayerType = type[nn.Module]


class ConvNormAct(nn.Sequential):
    """``conv(k×k, stride) → norm → act``; the conv has no bias because the norm follows."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        *,
        kernel_size: int = 3,
        stride: int = 1,
        norm_layer: LayerType = nn.BatchNorm2d,
        act_layer: LayerType = nn.ReLU,
    ) -> None:
        super().__init__(
            nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride, padding=kernel_size // 2, bias=False),
            norm_layer(out_channels),
            act_layer(),
        )


class BasicBlock(nn.Module):
    """Residual block of two 3×3 convs at constant width (ResNet "basic" block)."""

    def __init__(
        self, channels: int, *, norm_layer: LayerType = nn.BatchNorm2d, act_layer: LayerType = nn.ReLU
    ) -> None:
        super().__init__()
        self.conv1 = ConvNormAct(channels, channels, norm_layer=norm_layer, act_layer=act_layer)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.norm2 = norm_layer(channels)
        self.act = act_layer()

    def forward(self, x: Tensor) -> Tensor:
        """``B×C×H×W → B×C×H×W``."""
        return self.act(x + self.norm2(self.conv2(self.conv1(x))))


def init_weights(module: nn.Module) -> None:
    """Default initialisation, applied with ``module.apply``: He for convs, truncated normal for linears."""
    if isinstance(module, nn.Conv2d):
        nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.BatchNorm2d | nn.GroupNorm | nn.LayerNorm):
        if module.weight is not None:
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)


def prior_probability_bias(probability: float) -> float:
    """Logit bias that makes a sigmoid output start at ``probability`` (rare foreground classes)."""
    return -math.log((1.0 - probability) / probability)
