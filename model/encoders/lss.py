"""LSS-style lifting (Lift, Splat, Shoot; Philion & Fidler 2020): a depth distribution per pixel.

For every pixel of a camera's feature map the network predicts a categorical distribution over
``D`` depth bins (along the optical axis, 2–45 m by default) and a context vector.  Their outer
product places ``D`` weighted copies of the context along the pixel's ray (the *frustum*); the
frustum points are moved to the ego frame with the intrinsics and ``sensor2ego`` and summed into
the BEV cell they fall in (scatter-add, so any device works).  Unlike the geometric encoder the
depth is learned, not assumed to be the ground plane: the segmentation loss teaches it.

A per-cell *evidence* channel (the summed depth probability) tells the BEV head how much
image support each cell got, as the validity channel does for the geometric encoder.

``lift_scale = s`` splats onto an ``s``× finer grid and lets the head's first convolution
(stride ``s``) summarise each output cell, so a coarse BEV keeps where inside a cell a marking is.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from einops import rearrange
from torch import Tensor, nn

from nmp.contract.geometry import BevSpec
from nmp.model.encoders.backbone import ImageBackbone
from nmp.model.encoders.base import BevEncoder, bev_head, lift_grid, register_encoder
from nmp.model.encoders.camera import ImageSize, image_size_tensor, per_camera
from nmp.model.layers import LayerType, init_weights

__all__ = ["LSSEncoder", "depth_bin_centres", "frustum_points"]


def depth_bin_centres(depth_range_m: tuple[float, float], bins: int) -> Tensor:
    """``D`` depth-bin centres (metres along the optical axis), uniform over ``depth_range_m``."""
    near, far = depth_range_m
    if not 0 < near < far:
        raise ValueError(f"depth_range_m must be 0 < near < far, got {depth_range_m}")
    if bins < 1:
        raise ValueError(f"bins must be positive, got {bins}")
    step = (far - near) / bins
    return near + step * (torch.arange(bins, dtype=torch.float32) + 0.5)


def frustum_points(
    depths: Tensor,
    feature_hw: tuple[int, int],
    intrinsics: Tensor,
    sensor2ego: Tensor,
    image_size: Tensor,
) -> Tensor:
    """Ego-frame positions of every (depth bin, feature pixel) of every camera.

    Feature pixel ``(r, c)`` of an ``h'×w'`` map covers the same fraction of the image at any
    resolution, so its centre in the original image (the one ``intrinsics`` refer to, size
    ``image_size``) is ``u = (c + ½)·W/w' − ½`` (pixel centres at integers, as in
    :mod:`model.encoders.camera`).

    Args:
        depths: ``D`` depth-bin centres (metres along the optical axis).
        feature_hw: ``(h', w')`` of the feature map.
        intrinsics: ``B×N×3×3`` in pixels of the original image.
        sensor2ego: ``B×N×4×4`` rigid camera-to-ego transforms.
        image_size: ``B×N×2`` original ``(width, height)``.

    Returns:
        ``B×N×D×h'×w'×3`` ego-frame points (metres).
    """
    h, w = feature_hw
    dev = intrinsics.device
    cols = (torch.arange(w, device=dev, dtype=torch.float32) + 0.5) / w  # fractions of the image width
    rows = (torch.arange(h, device=dev, dtype=torch.float32) + 0.5) / h
    u = cols.view(1, 1, 1, w) * image_size[..., 0, None, None] - 0.5  # B×N×1×w
    v = rows.view(1, 1, h, 1) * image_size[..., 1, None, None] - 0.5  # B×N×h×1
    fx, fy = intrinsics[..., 0, 0, None, None], intrinsics[..., 1, 1, None, None]
    cx, cy = intrinsics[..., 0, 2, None, None], intrinsics[..., 1, 2, None, None]
    skew = intrinsics[..., 0, 1, None, None]
    y_over_z = (v - cy) / fy  # B×N×h×1
    x_over_z = (u - cx - skew * y_over_z) / fx  # B×N×h×w
    rays = torch.stack([x_over_z, y_over_z.expand_as(x_over_z), torch.ones_like(x_over_z)], dim=-1)  # B×N×h×w×3
    cam = rays.unsqueeze(2) * depths.to(dev).view(1, 1, -1, 1, 1, 1)  # B×N×D×h×w×3, z = depth
    rot, trans = sensor2ego[..., :3, :3], sensor2ego[..., :3, 3]
    return torch.einsum("bnij,bndhwj->bndhwi", rot, cam) + trans[:, :, None, None, None, :]


@register_encoder("lss")
class LSSEncoder(BevEncoder):
    """Image backbone → per-pixel depth distribution × context → frustum → sum-pooled BEV → conv head.

    Args:
        bev: the output grid.
        out_channels: ``C`` of the BEV features.
        context_channels: channels of the lifted context features.
        depth_range_m: near and far end of the depth bins (metres along the optical axis).
        depth_bins: ``D``, number of uniform depth bins.
        z_range_m: only frustum points with ego height in ``[z0, z1)`` are pooled (map elements lie on the ground).
        stride: image backbone stride (8 keeps the frustum small; 4 is finer).
        backbone_widths: channels of the backbone's three stages.
        image_channels: channels of the backbone output that the depth/context head reads.
        lift_scale: splat onto a ``lift_scale``× finer grid (see module docstring).
    """

    def __init__(
        self,
        *,
        bev: BevSpec,
        out_channels: int = 64,
        context_channels: int = 32,
        depth_range_m: Sequence[float] = (2.0, 45.0),
        depth_bins: int = 43,
        z_range_m: Sequence[float] = (-1.0, 3.0),
        stride: int = 8,
        backbone_widths: Sequence[int] = (16, 32, 64),
        image_channels: int = 64,
        lift_scale: int = 1,
        norm_layer: LayerType = nn.BatchNorm2d,
        act_layer: LayerType = nn.ReLU,
    ) -> None:
        super().__init__(bev=bev, out_channels=out_channels)
        if len(depth_range_m) != 2 or len(z_range_m) != 2 or not z_range_m[0] < z_range_m[1]:
            raise ValueError(f"depth_range_m and z_range_m must be (low, high), got {depth_range_m}, {z_range_m}")
        self.context_channels = context_channels
        self.splat_bev = lift_grid(bev, lift_scale)
        self.z_range_m = (float(z_range_m[0]), float(z_range_m[1]))
        self.register_buffer(
            "depths",
            depth_bin_centres((float(depth_range_m[0]), float(depth_range_m[1])), depth_bins),
            persistent=False,
        )
        self.backbone = ImageBackbone(
            widths=backbone_widths,
            out_channels=image_channels,
            stride=stride,
            norm_layer=norm_layer,
            act_layer=act_layer,
        )
        # One 1×1 conv gives both: D depth logits, then the context vector (as in LSS's CamEncode).
        self.depth_context = nn.Conv2d(image_channels, depth_bins + context_channels, 1)
        self.head = bev_head(
            context_channels + 1, out_channels, lift_scale=lift_scale, norm_layer=norm_layer, act_layer=act_layer
        )
        self.depth_context.apply(init_weights)

    @property
    def depth_bins(self) -> int:
        return self.depths.numel()

    def splat(self, points: Tensor, depth: Tensor, context: Tensor) -> Tensor:
        """Sum-pool weighted context features into the BEV grid.

        Args:
            points: ``B×N×D×h'×w'×3`` ego-frame frustum points.
            depth: ``B×N×D×h'×w'`` depth probabilities (each pixel's sum to 1 over ``D``).
            context: ``B×N×Cc×h'×w'`` context features.

        Returns:
            ``B×(Cc+1)×sH×sW``: the pooled context, then the pooled depth probability (evidence).
        """
        b = points.shape[0]
        height, width = self.splat_bev.shape
        r = self.splat_bev.resolution_m
        (x0, _), (y0, _) = self.splat_bev.x_range, self.splat_bev.y_range
        col = torch.floor((points[..., 0] - x0) / r).long()
        row = torch.floor((points[..., 1] - y0) / r).long()
        z = points[..., 2]
        keep = (
            (col >= 0)
            & (col < width)
            & (row >= 0)
            & (row < height)
            & (z >= self.z_range_m[0])
            & (z < self.z_range_m[1])
        )
        batch = torch.arange(b, device=points.device).view(b, 1, 1, 1, 1).expand_as(col)
        index = ((batch * height + row) * width + col)[keep]  # M flat cell indices
        # Outer product depth × [context, 1] only for the kept points (M × (Cc+1)).
        weighted = torch.cat([context, torch.ones_like(context[:, :, :1])], dim=2)
        weighted = rearrange(weighted, "b n c h w -> b n 1 h w c") * depth.unsqueeze(-1)
        values = weighted[keep]
        pooled = values.new_zeros(b * height * width, values.shape[-1]).index_add_(0, index, values)
        return rearrange(pooled, "(b h w) c -> b c h w", b=b, h=height, w=width)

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
        features = per_camera(lambda x: self.depth_context(self.backbone(x)), images)
        depth = features[:, :, : self.depth_bins].softmax(dim=2)
        context = features[:, :, self.depth_bins :]
        points = frustum_points(self.depths, features.shape[-2:], intrinsics.float(), sensor2ego.float(), size)
        return self.head(self.splat(points, depth, context))
