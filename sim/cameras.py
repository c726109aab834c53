"""A nuScenes-like six-camera surround rig and the pinhole camera model.

Mounting positions and yaws follow the nuScenes ``CAM_*`` calibrations (ego origin on the ground
below the rear axle, x forward, y left, z up).  The sensor is modelled as nuScenes' 1600 × 900
imager resized to the network input (128 × 352 by default, as HDMapNet does), so pixels are not
square: ``fx`` comes from the horizontal field of view, ``fy`` from the 16:9 sensor's vertical one.
Camera axes are the contract's: x right, y down, z forward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nmp.contract.scene import Camera

__all__ = ["CAMERA_NAMES", "Mount", "NUSCENES_MOUNTS", "camera_rays", "make_camera", "nuscenes_rig", "project"]

CAMERA_NAMES = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")

# Camera axes (x right, y down, z forward) expressed in the ego frame when the camera looks along ego x.
_CAM_TO_EGO_LEVEL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class Mount:
    """Where a camera sits on the car: position (m, ego frame), yaw (deg, left positive), downward pitch (deg), FOV."""

    name: str
    x: float
    y: float
    z: float
    yaw_deg: float
    hfov_deg: float = 70.0
    pitch_deg: float = 0.0


NUSCENES_MOUNTS = (
    Mount("CAM_FRONT", 1.70, 0.00, 1.51, 0.0),
    Mount("CAM_FRONT_RIGHT", 1.55, -0.49, 1.50, -55.0),
    Mount("CAM_FRONT_LEFT", 1.52, 0.49, 1.51, 55.0),
    Mount("CAM_BACK", 0.03, 0.00, 1.58, 180.0, hfov_deg=110.0),
    Mount("CAM_BACK_LEFT", 1.04, 0.48, 1.59, 110.0),
    Mount("CAM_BACK_RIGHT", 1.01, -0.48, 1.56, -110.0),
)


def make_camera(mount: Mount, height: int = 128, width: int = 352, sensor_aspect: float = 16 / 9) -> Camera:
    """A :class:`contract.scene.Camera` for ``mount`` at ``height × width`` pixels."""
    tan_h = math.tan(math.radians(mount.hfov_deg) / 2)
    fx = (width / 2) / tan_h
    fy = (height / 2) / (tan_h / sensor_aspect)  # vertical FOV of the 16:9 sensor, resized to `height`
    k = [[fx, 0.0, width / 2], [0.0, fy, height / 2], [0.0, 0.0, 1.0]]
    yaw, pitch = math.radians(mount.yaw_deg), math.radians(mount.pitch_deg)
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, math.cos(pitch), -math.sin(pitch)], [0, math.sin(pitch), math.cos(pitch)]])
    s2e = np.eye(4)
    s2e[:3, :3] = rz @ _CAM_TO_EGO_LEVEL @ rx  # pitch about the camera's x axis: positive tilts down
    s2e[:3, 3] = [mount.x, mount.y, mount.z]
    return Camera(name=mount.name, width=width, height=height, intrinsics=k, sensor2ego=s2e.tolist())


def nuscenes_rig(height: int = 128, width: int = 352, mounts: tuple[Mount, ...] = NUSCENES_MOUNTS) -> list[Camera]:
    """The six surround cameras, in nuScenes order."""
    return [make_camera(m, height, width) for m in mounts]


def camera_rays(camera: Camera, supersample: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Ray origin ``(3,)`` and unit directions ``(H·s, W·s, 3)`` in the ego frame, through (sub)pixel centres."""
    s = supersample
    k = np.asarray(camera.intrinsics)
    s2e = np.asarray(camera.sensor2ego)
    u = (np.arange(camera.width * s) + 0.5) / s
    v = (np.arange(camera.height * s) + 0.5) / s
    uu, vv = np.meshgrid(u, v)
    d_cam = np.stack([(uu - k[0, 2]) / k[0, 0], (vv - k[1, 2]) / k[1, 1], np.ones_like(uu)], axis=-1)
    d = d_cam @ s2e[:3, :3].T
    return s2e[:3, 3].copy(), d / np.linalg.norm(d, axis=-1, keepdims=True)


def project(camera: Camera, pts_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame points ``(N, 3)`` → pixel coordinates ``(N, 2)`` (u right, v down) and depth ``(N,)`` (m)."""
    s2e = np.asarray(camera.sensor2ego)
    p_cam = (np.asarray(pts_ego, dtype=np.float64) - s2e[:3, 3]) @ s2e[:3, :3]
    z = p_cam[:, 2]
    uvw = p_cam @ np.asarray(camera.intrinsics).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / z[:, None]
    return uv, z
