from __future__ import annotations

import pytest
import torch

from nmp.contract.geometry import BevSpec
from nmp.model import NMPModel
from nmp.model.encoders import LSSEncoder, available_encoders, build_encoder
from nmp.model.encoders.lss import depth_bin_centres, frustum_points
from nmp.model.testing import TINY_BEV, TINY_ORIGINAL_SIZE, surround_rig, tiny_config

LSS_KWARGS = {"image_channels": 8, "backbone_widths": (8, 8, 16), "context_channels": 6, "depth_bins": 12}


def _front_camera(image_size: tuple[int, int] = TINY_ORIGINAL_SIZE) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    intrinsics, sensor2ego = surround_rig(image_size, yaws_deg=(0.0,))
    return intrinsics[None], sensor2ego[None], torch.tensor(image_size, dtype=torch.float32).expand(1, 1, 2)


def test_registered_and_built_by_name() -> None:
    assert "lss" in available_encoders()
    encoder = build_encoder("lss", bev=TINY_BEV, out_channels=8, **LSS_KWARGS)
    assert isinstance(encoder, LSSEncoder) and encoder.depth_bins == 12


def test_depth_bins_are_uniform_centres() -> None:
    d = depth_bin_centres((2.0, 45.0), 43)
    assert d[0].item() == pytest.approx(2.5) and d[-1].item() == pytest.approx(44.5)
    with pytest.raises(ValueError):
        depth_bin_centres((5.0, 2.0), 4)


@pytest.mark.parametrize("stride", [4, 8])
def test_output_shape_finite_and_every_parameter_gets_a_gradient(frame, stride: int) -> None:
    images, intrinsics, sensor2ego = frame
    encoder = LSSEncoder(bev=TINY_BEV, out_channels=12, stride=stride, **LSS_KWARGS).train()
    out = encoder(images, intrinsics, sensor2ego, image_size=TINY_ORIGINAL_SIZE)
    assert out.shape == (2, 12, *TINY_BEV.shape)
    assert torch.isfinite(out).all()
    out.square().mean().backward()
    missing = [n for n, p in encoder.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing


def test_lift_scale_splats_finer_and_outputs_the_coarse_grid(frame) -> None:
    images, intrinsics, sensor2ego = frame
    coarse = BevSpec(TINY_BEV.x_range, TINY_BEV.y_range, 2 * TINY_BEV.resolution_m)
    encoder = LSSEncoder(bev=coarse, out_channels=6, lift_scale=2, **LSS_KWARGS)
    assert encoder.splat_bev == TINY_BEV
    out = encoder(images, intrinsics, sensor2ego, image_size=TINY_ORIGINAL_SIZE)
    assert out.shape == (2, 6, *coarse.shape)
    with pytest.raises(ValueError, match="lift_scale"):
        LSSEncoder(bev=coarse, out_channels=6, lift_scale=0)


def test_frustum_centre_pixel_lies_on_the_optical_axis_at_each_depth() -> None:
    intrinsics, sensor2ego, size = _front_camera()
    depths = torch.tensor([5.0, 10.0])
    # 11 columns: the middle feature column is centred on the principal point (cx = (W − 1) / 2).
    pts = frustum_points(depths, (4, 11), intrinsics, sensor2ego, size)
    assert pts.shape == (1, 1, 2, 4, 11, 3)
    cam_x, cam_z = sensor2ego[0, 0, 0, 3].item(), sensor2ego[0, 0, 2, 3].item()
    for k, d in enumerate(depths.tolist()):
        centre = pts[0, 0, k, :, 5]  # all rows of the middle column
        assert centre[:, 0] == pytest.approx(torch.full((4,), cam_x + d), abs=1e-4)  # x forward = depth
        assert centre[:, 1].abs().max().item() == pytest.approx(0.0, abs=1e-5)  # straight ahead
        assert (centre[2:, 2] < cam_z).all() and (centre[:2, 2] > cam_z).all()  # image rows below the centre: lower
    # Resizing the features keeps the geometry: the same fraction of the image maps to the same ray.
    coarse = frustum_points(depths, (2, 11), intrinsics, sensor2ego, size)
    assert coarse[0, 0, :, :, 5, 1].abs().max().item() == pytest.approx(0.0, abs=1e-5)


def test_a_point_straight_ahead_lands_in_the_right_bev_cell() -> None:
    # 21 rows so that one row of cells is centred on the ego x axis.
    bev = BevSpec(x_range=(-15.0, 15.0), y_range=(-3.15, 3.15), resolution_m=0.3)
    encoder = LSSEncoder(bev=bev, out_channels=4, depth_range_m=(2.0, 14.0), depth_bins=6, z_range_m=(-10.0, 10.0))
    intrinsics, sensor2ego, size = _front_camera()
    h, w, bin_k = 4, 11, 3  # bin 3 of 6 over 2–14 m: centre at 9 m
    points = frustum_points(encoder.depths, (h, w), intrinsics, sensor2ego, size)
    depth = torch.zeros(1, 1, 6, h, w)
    depth[:, :, bin_k] = 1.0  # every pixel certain of 9 m
    context = torch.zeros(1, 1, 1, h, w)
    context[0, 0, 0, :, 5] = 1.0  # only the centre column carries a feature
    pooled = encoder.splat(points, depth, context)
    feature, evidence = pooled[0, 0], pooled[0, 1]
    x = sensor2ego[0, 0, 0, 3].item() + 9.0
    row, col = bev.height // 2, int((x - bev.x_range[0]) // bev.resolution_m)
    assert feature[row, col].item() == pytest.approx(h)  # the whole centre column, every row
    assert feature.sum().item() == pytest.approx(h)  # and nowhere else
    inside = (points[0, 0, bin_k, :, :, 1].abs() < 3.15).sum().item()  # 9 m ahead, within ±3.15 m sideways
    assert evidence.sum().item() == pytest.approx(inside) and h < inside < h * w
    assert evidence[:, : bev.width // 2].sum() == 0  # nothing behind the front camera


def test_points_outside_the_bev_or_height_range_are_dropped() -> None:
    encoder = LSSEncoder(bev=TINY_BEV, out_channels=4, depth_range_m=(20.0, 30.0), depth_bins=2)
    intrinsics, sensor2ego, size = _front_camera()
    points = frustum_points(encoder.depths, (4, 11), intrinsics, sensor2ego, size)
    pooled = encoder.splat(points, torch.full((1, 1, 2, 4, 11), 0.5), torch.ones(1, 1, 1, 4, 11))
    assert pooled.abs().sum() == 0  # 20–30 m ahead is beyond the 6 m tiny BEV


def test_nmp_model_with_the_lss_encoder(frame) -> None:
    model = NMPModel(tiny_config("nmp", encoder="lss", encoder_kwargs=LSS_KWARGS))
    out = model(*frame, image_size=TINY_ORIGINAL_SIZE)
    assert out.logits.shape == (2, 3, 2 * TINY_BEV.height, 2 * TINY_BEV.width)
    assert torch.isfinite(out.logits).all()
