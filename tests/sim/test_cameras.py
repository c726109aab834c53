import numpy as np

from nmp.sim.cameras import CAMERA_NAMES, camera_rays, nuscenes_rig, project


def test_rig_is_nuscenes_like():
    rig = nuscenes_rig()
    assert [c.name for c in rig] == list(CAMERA_NAMES)
    for cam in rig:
        assert (cam.height, cam.width) == (128, 352)
        m = np.asarray(cam.sensor2ego)
        assert np.allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3)) and np.isclose(np.linalg.det(m[:3, :3]), 1)
        assert 1.4 < m[2, 3] < 1.7


def test_optical_axis_projects_to_principal_point():
    for cam in nuscenes_rig(64, 176):
        m = np.asarray(cam.sensor2ego)
        p = m[:3, 3] + 10 * m[:3, 2]  # 10 m along camera z
        uv, depth = project(cam, p[None])
        assert np.allclose(uv[0], [88, 32]) and np.isclose(depth[0], 10)


def test_front_camera_looks_forward_and_rays_roundtrip():
    front, back = nuscenes_rig()[0], nuscenes_rig()[3]
    assert project(front, np.array([[20.0, 0.0, 0.0]]))[1][0] > 0
    assert project(back, np.array([[20.0, 0.0, 0.0]]))[1][0] < 0
    o, d = camera_rays(front)
    uv, _ = project(front, (o + 7.0 * d[40, 100])[None])
    assert np.allclose(uv[0], [100.5, 40.5])
