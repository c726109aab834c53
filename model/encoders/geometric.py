"""Geometric (IPM-style) lifting: sample image features where each BEV cell centre projects.

For every BEV cell centre at each of a few heights ``z`` above the ego ground plane, project the
3-D point into every camera, bilinearly sample that camera's feature map, and average over the
cameras that see it (in front of the camera, inside the image).  A validity channel per height
(``1`` = at least one camera sees the point) tells the BEV head where there is no evidence.
No learned depth: it is exact for things on the ground plane, which is where map elements live.

``lift_scale = s`` samples on an ``s``× finer grid and lets the head's first convolution (stride
``s``) summarise each output cell's ``s×s`` samples, so a coarse BEV does not alias thin markings.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from nmp.contract.geometry import BevSpec
from nmp.model.encoders.backbone import ImageBackbone
from nmp.model.encoders.base import BevEncoder, bev_head, lift_grid, register_encoder
from nmp.model.encoders.camera import ImageSize, image_size_tensor, per_camera, project_to_image
from nmp.model.layers import LayerType

__all__ = ["GeometricEncoder", "bev_points"]


def bev_points(bev: BevSpec, heights: Sequence[float]) -> Tensor:
    """Ego-frame 3-D points of every BEV cell centre at every height: ``(Z·H·W)×3`` float32, metres.

    Ordered height-major, then rows (ego y ascending), then columns (ego x ascending).
    """
    xy = torch.as_tensor(bev.cell_centres(), dtype=torch.float32)  # H×W×2
    layers = [torch.cat([xy, torch.full_like(xy[..., :1], z)], dim=-1) for z in heights]
    return rearrange(torch.stack(layers), "z h w i -> (z h w) i")


@register_encoder("geometric")
class GeometricEncoder(BevEncoder):
    """Image backbone → projective sampling onto the BEV grid → small BEV conv head.

    Args:
        bev: the output grid.
        out_channels: ``C`` of the BEV features.
        image_channels: channels of the image feature maps that get sampled.
        stride: image backbone stride (4 or 8).
        heights: heights above the ego ground plane (metres) at which cell centres are sampled.
        backbone_widths: channels of the backbone's three stages.
        min_depth_m: minimum depth along the optical axis for a point to count as seen.
        lift_scale: sample ``lift_scale × lift_scale`` points per BEV cell (see module docstring).
    """

    def __init__(
        self,
        *,
        bev: BevSpec,
        out_channels: int = 64,
        image_channels: int = 64,
        stride: int = 4,
        heights: Sequence[float] = (0.0,),
        backbone_widths: Sequence[int] = (16, 32, 64),
        min_depth_m: float = 0.5,
        lift_scale: int = 1,
        norm_layer: LayerType = nn.BatchNorm2d,
        act_layer: LayerType = nn.ReLU,
    ) -> None:
        super().__init__(bev=bev, out_channels=out_channels)
        if not heights:
            raise ValueError("heights must name at least one height")
        self.heights = tuple(float(z) for z in heights)
        self.lift_bev = lift_grid(bev, lift_scale)
        self.min_depth_m = min_depth_m
        self.backbone = ImageBackbone(
            widths=backbone_widths,
            out_channels=image_channels,
            stride=stride,
            norm_layer=norm_layer,
            act_layer=act_layer,
        )
        # Derived from the BEV spec, so not part of the state dict.
        self.register_buffer("points", bev_points(self.lift_bev, self.heights), persistent=False)
        lifted = len(self.heights) * (image_channels + 1)
        self.head = bev_head(lifted, out_channels, lift_scale=lift_scale, norm_layer=norm_layer, act_layer=act_layer)

    def lift(self, features: Tensor, intrinsics: Tensor, sensor2ego: Tensor, image_size: Tensor) -> Tensor:
        """Sample image features at the BEV points and average over the cameras that see them.

        Args:
            features: ``B×N×Cf×h'×w'`` image feature maps.
            intrinsics, sensor2ego, image_size: as in :func:`~model.encoders.camera.project_to_image`.

        Returns:
            ``B×(Z·(Cf+1))×sH×sW``: per height, the mean feature then the validity channel (``s = lift_scale``).
        """
        b, n = features.shape[:2]
        grid, valid = project_to_image(self.points, intrinsics, sensor2ego, image_size, min_depth_m=self.min_depth_m)
        sampled = F.grid_sample(
            rearrange(features, "b n c h w -> (b n) c h w"),
            rearrange(grid, "b n p i -> (b n) 1 p i"),
            mode="bilinear",
            padding_mode="zeros",
            align_corners=False,
        )
        sampled = rearrange(sampled, "(b n) c 1 p -> b n c p", b=b, n=n)
        mask = rearrange(valid, "b n p -> b n 1 p").to(sampled.dtype)
        count = mask.sum(dim=1)  # B×1×P: cameras that see each point
        mean = (sampled * mask).sum(dim=1) / count.clamp(min=1.0)
        lifted = torch.cat([mean, (count > 0).to(mean.dtype)], dim=1)
        h, w = self.lift_bev.shape
        return rearrange(lifted, "b c (z h w) -> b (z c) h w", z=len(self.heights), h=h, w=w)

    def forward(
        self,
        images: Tensor,
        intrinsics: Tensor,
        sensor2ego: Tensor,
        *,
        image_size: ImageSize | None = None,
    ) -> Tensor:
        """``B×N×3×h×w`` images in ``[0, 1]`` → ``B×C×H×W`` BEV features (see :class:`BevEncoder`)."""
        size = image_size_tensor(image_size, images)
        features = per_camera(self.backbone, images)
        return self.head(self.lift(features, intrinsics.float(), sensor2ego.float(), size))
