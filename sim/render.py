"""Surround-camera images of a world: a vectorised ray caster over the ground plane and vehicle boxes.

For every (sub)pixel a ray leaves the camera; it hits the ground ``z = 0`` (textured by
:class:`sim.texture.WorldTexture`, mip level from the ray's footprint, so distance blurs), the
nearest vehicle box (ray–slab test; the nearest hit wins), or the sky with a distant skyline.
Weather and light then act on the result:

* ``clear`` — sun, soft vehicle shadows, light haze;
* ``rain`` — dark overcast, wet surfaces mirror the sky (Fresnel, stronger in puddles), darker
  asphalt, heavy fog, lens blur, water drops on the lens, more sensor noise;
* ``night`` — starlight ambient, the car's low beams (and red tail glow), street lamps along the
  curbs, other cars' head/tail lights, high-gain noise;
* ``night-rain`` — both, with lamp highlights on the wet road.

Everything random is drawn from the ``seed`` passed to :meth:`Renderer.render`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageFilter

from nmp.contract.geometry import Pose
from nmp.contract.scene import WEATHERS, Camera
from nmp.maps.polyline import arc_lengths, points_at
from nmp.maps.raster import SpatialIndex
from nmp.maps.world import World
from nmp.sim.cameras import camera_rays, project
from nmp.sim.texture import WorldTexture, value_noise

__all__ = ["LIGHTING", "Lighting", "Renderer", "Vehicle"]


@dataclass(frozen=True)
class Vehicle:
    """Another road user, a car-shaped pair of boxes on the ground: centre ``(x, y)`` (map, m), ``yaw`` (rad)."""

    x: float
    y: float
    yaw: float
    length: float = 4.6
    width: float = 1.9
    height: float = 1.5
    color: tuple[int, int, int] = (150, 20, 25)


@dataclass(frozen=True)
class Lighting:
    """One weather/light condition (colours in display space, 0–1)."""

    sun: float  # direct light on the ground, 0 at night
    ambient: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]
    sky_zenith: tuple[float, float, float]
    fog: tuple[float, float, float]
    fog_m: float  # distance at which 63 % of the colour is fog
    wet: float  # 0 dry … 1 soaked
    blur_px: float
    lod_bias: float
    read_noise: float  # σ of additive noise, 0–1
    shot_noise: float  # σ of signal-dependent noise at full scale
    lights: bool  # headlights and street lamps on
    drops: int  # water drops on each lens


LIGHTING: dict[str, Lighting] = {
    "clear": Lighting(
        1.0,
        (0.38, 0.40, 0.45),
        (0.80, 0.86, 0.94),
        (0.36, 0.55, 0.86),
        (0.78, 0.83, 0.9),
        400.0,
        0.0,
        0.0,
        0.0,
        0.006,
        0.01,
        False,
        0,
    ),
    "rain": Lighting(
        0.0,
        (0.62, 0.64, 0.68),
        (0.64, 0.66, 0.69),
        (0.42, 0.44, 0.48),
        (0.60, 0.62, 0.65),
        90.0,
        1.0,
        0.8,
        0.6,
        0.012,
        0.02,
        False,
        5,
    ),
    "night": Lighting(
        0.0,
        (0.035, 0.04, 0.055),
        (0.07, 0.06, 0.06),
        (0.01, 0.012, 0.025),
        (0.05, 0.045, 0.045),
        160.0,
        0.0,
        0.3,
        0.3,
        0.03,
        0.05,
        True,
        0,
    ),
    "night-rain": Lighting(
        0.0,
        (0.03, 0.035, 0.045),
        (0.08, 0.07, 0.065),
        (0.012, 0.014, 0.022),
        (0.06, 0.055, 0.055),
        70.0,
        1.0,
        0.9,
        0.8,
        0.035,
        0.06,
        True,
        5,
    ),
}
assert set(LIGHTING) == set(WEATHERS)

_SUN = np.array([0.45, 0.35, 0.82]) / np.linalg.norm([0.45, 0.35, 0.82])
_LAMP_COLOR = np.array([1.0, 0.8, 0.52], dtype=np.float32)
_LAMP_SPACING_M, _LAMP_HEIGHT_M, _LAMP_RADIUS_M, _LAMP_REACH_M = 28.0, 7.0, 9.0, 55.0
_BEAM_COLOR = np.array([1.0, 0.97, 0.9], dtype=np.float32)


@dataclass(frozen=True)
class _Box:
    centre: np.ndarray  # (3,) map frame
    half: np.ndarray  # (3,) half extents, box frame
    yaw: float
    color: np.ndarray  # (3,) 0–1
    part: str  # "body", "cabin" (a vehicle); "post", "lamp" (a street lamp)


def _boxes(v: Vehicle) -> list[_Box]:
    body_top = 0.62 * v.height
    color = np.asarray(v.color, dtype=np.float32) / 255
    body = _Box(
        np.array([v.x, v.y, (0.18 + body_top) / 2]),
        np.array([v.length / 2, v.width / 2, (body_top - 0.18) / 2]),
        v.yaw,
        color,
        "body",
    )
    c, s = math.cos(v.yaw), math.sin(v.yaw)
    back = -0.08 * v.length  # cabin sits a little behind the middle
    cabin = _Box(
        np.array([v.x + c * back, v.y + s * back, (body_top + v.height) / 2]),
        np.array([0.28 * v.length, 0.44 * v.width, (v.height - body_top) / 2]),
        v.yaw,
        color,
        "cabin",
    )
    return [body, cabin]


_POST_GREY = np.array([0.32, 0.33, 0.34], dtype=np.float32)


def _lamp_post(xy: np.ndarray) -> list[_Box]:
    """A street lamp: a thin mast and a lamp head at ``_LAMP_HEIGHT_M`` (it lights the road at night)."""
    x, y = float(xy[0]), float(xy[1])
    mast = _Box(
        np.array([x, y, _LAMP_HEIGHT_M / 2]), np.array([0.08, 0.08, _LAMP_HEIGHT_M / 2]), 0.0, _POST_GREY, "post"
    )
    head = _Box(np.array([x, y, _LAMP_HEIGHT_M]), np.array([0.3, 0.3, 0.09]), 0.0, _POST_GREY, "lamp")
    return [mast, head]


_CONE_SPACING_M, _CONE_HALF = 2.5, np.array([0.17, 0.17, 0.36])
_CONE_ORANGE = np.array([0.95, 0.38, 0.05], dtype=np.float32)


def _cone(xy: np.ndarray) -> _Box:
    """A traffic cone of road works: an orange post with a white reflective band."""
    return _Box(np.array([xy[0], xy[1], _CONE_HALF[2]]), _CONE_HALF, 0.0, _CONE_ORANGE, "cone")


def _cones(world: World) -> np.ndarray:
    """Cone positions ``(M, 2)``: every ``_CONE_SPACING_M`` along every road-works line, both ends included."""
    out = []
    for ln in world.works:
        arc = arc_lengths(ln.points)
        out.append(points_at(ln.points, np.linspace(0.0, arc[-1], max(2, round(arc[-1] / _CONE_SPACING_M) + 1)), arc))
    return np.concatenate(out) if out else np.zeros((0, 2))


def _lamp_posts(world: World) -> np.ndarray:
    """Street lamp positions ``(M, 2)``: every ``_LAMP_SPACING_M`` along every road boundary."""
    out = []
    for ln in world.boundaries:
        arc = arc_lengths(ln.points)
        out.append(points_at(ln.points, np.arange(_LAMP_SPACING_M / 2, arc[-1], _LAMP_SPACING_M), arc))
    return np.concatenate(out) if out else np.zeros((0, 2))


def _lerp(a: tuple[float, ...], b: tuple[float, ...], t: np.ndarray) -> np.ndarray:
    a_, b_ = np.asarray(a, dtype=np.float32), np.asarray(b, dtype=np.float32)
    return a_ + (b_ - a_) * t[:, None]


class Renderer:
    """Renders one world through a camera rig.

    Args:
        world: the vector map.
        cameras: calibrations (:func:`sim.cameras.nuscenes_rig`).
        supersample: rays per pixel along each axis (1 = one ray through each pixel centre).
        range_m: ground farther than this from the car is drawn as distant ground (fog colour blend).
        texture: share a :class:`WorldTexture` between renderers of the same world.
    """

    def __init__(
        self,
        world: World,
        cameras: Sequence[Camera],
        *,
        supersample: int = 1,
        range_m: float = 60.0,
        texture: WorldTexture | None = None,
        seed: int = 0,
    ) -> None:
        self.world, self.cameras, self.ss, self.range_m = world, list(cameras), supersample, range_m
        self.texture = texture or WorldTexture(world, seed=seed)
        self._rays = [camera_rays(c, supersample) for c in self.cameras]
        self._pixel_angle = [
            1.0 / math.sqrt(c.intrinsics[0][0] * c.intrinsics[1][1]) / supersample for c in self.cameras
        ]
        lamps = _lamp_posts(world)
        self._lamps = SpatialIndex(list(lamps.reshape(-1, 1, 2)))
        self._cones = SpatialIndex(list(_cones(world).reshape(-1, 1, 2)))
        self._skyline_seed = seed + 17

    # ------------------------------------------------------------------ public
    def render(
        self,
        pose: Pose,
        *,
        weather: str = "clear",
        vehicles: Sequence[Vehicle] = (),
        seed: int = 0,
    ) -> dict[str, np.ndarray]:
        """Images of every camera at ``pose``: name → ``H × W × 3`` uint8."""
        if weather not in LIGHTING:
            raise ValueError(f"weather must be one of {sorted(LIGHTING)}, got {weather!r}")
        light = LIGHTING[weather]
        r = self.range_m + 8
        mosaic = self.texture.mosaic(pose.x - r, pose.y - r, pose.x + r, pose.y + r)
        near = [v for v in vehicles if math.hypot(v.x - pose.x, v.y - pose.y) < self.range_m + 20]
        posts = np.array(self._lamps.query(pose.x - r, pose.y - r, pose.x + r, pose.y + r)).reshape(-1, 2)
        # Lamps farther than this light only the last few rows above the horizon: leave them out.
        posts = posts[np.hypot(posts[:, 0] - pose.x, posts[:, 1] - pose.y) < _LAMP_REACH_M]
        boxes = [b for v in near for b in _boxes(v)] + [b for xy in posts for b in _lamp_post(xy)]
        cones = np.array(self._cones.query(pose.x - r, pose.y - r, pose.x + r, pose.y + r)).reshape(-1, 2)
        boxes += [_cone(xy) for xy in cones]
        lamps = posts if light.lights else np.zeros((0, 2))
        out = {}
        for k, cam in enumerate(self.cameras):
            rng = np.random.default_rng([seed & 0xFFFFFFFF, k])
            img = self._render_camera(k, pose, light, mosaic, boxes, near, lamps)
            out[cam.name] = self._sensor(img, light, rng)
        return out

    # ----------------------------------------------------------------- helpers
    def _render_camera(self, k, pose, light, mosaic, boxes, vehicles, lamps) -> np.ndarray:
        cam = self.cameras[k]
        o_ego, d_ego = self._rays[k]
        h, w = d_ego.shape[:2]
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        d = (d_ego.reshape(-1, 3) @ rot.T).astype(np.float64)
        o = np.array([*pose.ego_to_global(o_ego[:2]), o_ego[2]])
        n = d.shape[0]

        # Ground hits.
        down = d[:, 2] < -1e-4
        t_ground = np.full(n, np.inf)
        t_ground[down] = -o[2] / d[down, 2]
        t_ground[t_ground > 1e4] = np.inf

        # Vehicles: nearest box hit.
        t_box = np.full(n, np.inf)
        box_id = np.full(n, -1)
        box_axis = np.zeros(n, dtype=np.int64)
        box_sign = np.zeros(n)
        box_local = np.zeros((n, 3))
        for b_i, b in enumerate(boxes):
            rays = self._rays_near_box(k, pose, b, w, h)
            if rays is not None and rays.size == 0:
                continue
            dsel = d if rays is None else d[rays]
            cb, sb = math.cos(b.yaw), math.sin(b.yaw)
            to_local = np.array([[cb, sb, 0], [-sb, cb, 0], [0, 0, 1]])
            ol = to_local @ (o - b.centre)
            dl = dsel @ to_local.T
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / dl
                t1, t2 = (-b.half - ol) * inv, (b.half - ol) * inv
            tlo = np.nan_to_num(np.minimum(t1, t2), nan=-np.inf)
            thi = np.nan_to_num(np.maximum(t1, t2), nan=np.inf)
            t_in, t_out = tlo.max(axis=1), thi.min(axis=1)
            idx = np.arange(n) if rays is None else rays
            hit_local = (t_out >= t_in) & (t_in > 0) & (t_in < t_box[idx])
            if hit_local.any():
                hit = idx[hit_local]
                t_box[hit] = t_in[hit_local]
                box_id[hit] = b_i
                ax = tlo[hit_local].argmax(axis=1)
                box_axis[hit] = ax
                box_sign[hit] = -np.sign(dl[hit_local, ax])
                box_local[hit] = ol + dl[hit_local] * t_in[hit_local, None]

        color = np.zeros((n, 3), dtype=np.float32)
        t_hit = np.minimum(t_ground, t_box)

        ground = np.isfinite(t_ground) & (t_ground <= t_box)
        g = np.flatnonzero(ground)
        if g.size:
            color[g] = self._shade_ground(g, o, d, t_ground, pose, light, mosaic, vehicles, lamps, self._pixel_angle[k])
        bx = np.flatnonzero(np.isfinite(t_box) & (t_box < t_ground))
        if bx.size:
            p = o + d[bx] * t_box[bx, None]
            color[bx] = self._shade_boxes(
                p, d[bx], boxes, box_id[bx], box_axis[bx], box_sign[bx], box_local[bx], light, pose, lamps
            )
        sky = np.flatnonzero(~np.isfinite(t_hit))
        if sky.size:
            color[sky] = self._shade_sky(d[sky], light)

        # Atmospheric perspective.
        fin = np.isfinite(t_hit)
        f = (1.0 - np.exp(-t_hit[fin] / light.fog_m)).astype(np.float32)[:, None]
        color[fin] = color[fin] * (1 - f) + np.asarray(light.fog, dtype=np.float32) * f

        img = color.reshape(h, w, 3)
        if self.ss > 1:
            img = img.reshape(cam.height, self.ss, cam.width, self.ss, 3).mean(axis=(1, 3))
        return img

    def _rays_near_box(self, k: int, pose: Pose, b: _Box, w: int, h: int) -> np.ndarray | None:
        """Indices of the (sub)pixel rays that can hit box ``b`` (its projected bounding rectangle).

        ``None`` means "test them all" (a corner behind the camera plane); an empty array: none can.
        """
        cam = self.cameras[k]
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        cb, sb = math.cos(b.yaw), math.sin(b.yaw)
        local = signs * b.half
        corners = np.stack(
            [
                b.centre[0] + cb * local[:, 0] - sb * local[:, 1],
                b.centre[1] + sb * local[:, 0] + cb * local[:, 1],
                b.centre[2] + local[:, 2],
            ],
            axis=-1,
        )
        ego = np.c_[pose.global_to_ego(corners[:, :2]), corners[:, 2]]
        uv, depth = project(cam, ego)
        if (depth <= 0.05).all():
            return np.zeros(0, dtype=np.int64)
        if (depth <= 0.05).any():
            return None
        s = self.ss
        u0, v0 = np.floor(uv.min(axis=0) * s).astype(int) - 1
        u1, v1 = np.ceil(uv.max(axis=0) * s).astype(int) + 1
        u0, u1, v0, v1 = max(u0, 0), min(u1, w), max(v0, 0), min(v1, h)
        if u0 >= u1 or v0 >= v1:
            return np.zeros(0, dtype=np.int64)
        rows, cols = np.mgrid[v0:v1, u0:u1]
        return (rows * w + cols).ravel()

    def _shade_ground(self, g, o, d, t_ground, pose, light, mosaic, vehicles, lamps, pixel_angle) -> np.ndarray:
        t = t_ground[g]
        dg = d[g]
        p = o + dg * t[:, None]
        dz = np.abs(dg[:, 2])
        # Footprint: across the ray t·α, along it t·α/|dz|; the geometric mean is a cheap anisotropic compromise.
        footprint = t * pixel_angle / np.sqrt(np.maximum(dz, 1e-3))
        lod = np.log2(np.maximum(footprint / mosaic.texel_m, 1e-6)) + light.lod_bias
        tex, inside = mosaic.sample(p[:, 0], p[:, 1], lod)
        albedo = tex[:, :3] / 255
        mirror = tex[:, 3] / 255
        far = ~inside | (np.hypot(p[:, 0] - pose.x, p[:, 1] - pose.y) > self.range_m)
        if far.any():
            albedo[far] = mosaic.levels[-1][..., :3].reshape(-1, 3).mean(axis=0) / 255
            mirror[far] = 0.4

        # Shadows of vehicles (soft contact shadow under each body).
        occl = np.zeros(g.size, dtype=np.float32)
        for v in vehicles:
            cv, sv = math.cos(v.yaw), math.sin(v.yaw)
            qx = cv * (p[:, 0] - v.x) + sv * (p[:, 1] - v.y)
            qy = -sv * (p[:, 0] - v.x) + cv * (p[:, 1] - v.y)
            sdf = np.maximum(np.abs(qx) - v.length / 2, np.abs(qy) - v.width / 2)
            occl = np.maximum(occl, np.clip(0.6 - sdf / 0.6, 0, 1))

        wet = light.wet
        if wet:
            albedo = albedo * (1 - 0.35 * wet * mirror[:, None])  # wet surfaces darken
        ambient = np.asarray(light.ambient, dtype=np.float32)
        illum = ambient[None, :] * (1 - 0.5 * occl[:, None])
        if light.sun:
            illum = illum + light.sun * 0.62 * (1 - 0.85 * occl[:, None])
        if light.lights:
            illum = illum + self._artificial_light(p, pose, lamps)[0]
        color = albedo * illum

        if wet:
            puddle = np.clip((value_noise(p[:, 0], p[:, 1], 3.0, 99) - 0.45) * 3, 0, 1)
            fresnel = 0.04 + 0.96 * (1 - dz) ** 5
            refl = np.clip(fresnel * (0.35 + 0.65 * puddle) * mirror * wet, 0, 0.9)[:, None]
            r = dg * np.array([1, 1, -1])
            color = color * (1 - refl) + self._shade_sky(r, light, skyline=False) * refl
            if light.lights and len(lamps):
                color = color + self._lamp_glints(p, r, lamps) * (0.3 + puddle[:, None]) * mirror[:, None] * wet
        return color

    def _artificial_light(self, p: np.ndarray, pose: Pose, lamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Light ``(N, 3)`` falling on ground points ``p`` from the car's lamps and the street lamps."""
        ego = pose.global_to_ego(p[:, :2])
        dx = ego[:, 0] - 3.6
        ang = np.arctan2(np.abs(ego[:, 1]), np.maximum(dx, 1e-3))
        beam = np.where(dx > 0, np.exp(-((ang / 0.42) ** 2)) / (1 + (dx / 16) ** 2) * np.clip(dx / 3, 0, 1), 0)
        illum = 2.0 * beam[:, None] * _BEAM_COLOR
        tail = np.exp(-((np.hypot(ego[:, 0] + 1.2, ego[:, 1]) / 3.0) ** 2)) * (ego[:, 0] < -0.8)
        illum = illum + 0.25 * tail[:, None] * np.array([1.0, 0.08, 0.05], dtype=np.float32)
        lamp = np.zeros(p.shape[0], dtype=np.float32)
        if len(lamps):
            dx = p[:, 0:1].astype(np.float32) - lamps[None, :, 0].astype(np.float32)  # (N, M)
            dy = p[:, 1:2].astype(np.float32) - lamps[None, :, 1].astype(np.float32)
            lamp = (1.1 / (1 + (dx * dx + dy * dy) * (1 / _LAMP_RADIUS_M**2)) ** 1.5).sum(axis=1)
        return illum + lamp[:, None] * _LAMP_COLOR, lamp

    def _lamp_glints(self, p: np.ndarray, r: np.ndarray, lamps: np.ndarray) -> np.ndarray:
        """Mirror highlights of street lamps on a wet road: along the reflected ray ``r``."""
        lx = lamps[None, :, 0].astype(np.float32) - p[:, 0:1].astype(np.float32)  # (N, M)
        ly = lamps[None, :, 1].astype(np.float32) - p[:, 1:2].astype(np.float32)
        dist = np.sqrt(lx * lx + ly * ly + _LAMP_HEIGHT_M**2)
        r32 = r.astype(np.float32)
        lobe = np.clip((lx * r32[:, 0:1] + ly * r32[:, 1:2] + _LAMP_HEIGHT_M * r32[:, 2:3]) / dist, 0, 1)
        for _ in range(6):  # cos^64 by squaring: a tight mirror lobe, much cheaper than a float power
            lobe = lobe * lobe
        acc = (lobe * (1.5 / (1 + (dist / 40) ** 2))).sum(axis=1)
        return acc[:, None] * _LAMP_COLOR

    def _shade_boxes(self, p, d, boxes, ids, axis, sign, local, light, pose, lamps) -> np.ndarray:
        color = np.zeros((p.shape[0], 3), dtype=np.float32)
        emissive = np.zeros((p.shape[0], 3), dtype=np.float32)
        for b_i in np.unique(ids):
            b = boxes[b_i]
            sel = np.flatnonzero(ids == b_i)
            ax, sg, q = axis[sel], sign[sel], local[sel]
            alb = np.repeat(b.color[None, :], sel.size, axis=0)
            n_local = np.zeros((sel.size, 3))
            n_local[np.arange(sel.size), ax] = sg
            cb, sb = math.cos(b.yaw), math.sin(b.yaw)
            n_map = np.stack(
                [cb * n_local[:, 0] - sb * n_local[:, 1], sb * n_local[:, 0] + cb * n_local[:, 1], n_local[:, 2]],
                axis=-1,
            )
            hx, hy, hz = b.half
            zq = q[:, 2]  # relative to box centre
            if b.part == "cabin":
                side = ax < 2
                u = np.where(ax == 0, np.abs(q[:, 1]) / hy, np.abs(q[:, 0]) / hx)
                glass = side & (u < 0.88) & (zq > -hz * 0.8) & (zq < hz * 0.75)
                dn = d[sel]
                r = dn - 2 * (dn * n_map).sum(1, keepdims=True) * n_map  # mirror off the window
                sky = self._shade_sky(r, light, skyline=False)
                alb[glass] = 0.06 + 0.5 * sky[glass] * (0.3 if light.lights else 1.0)
            elif b.part == "lamp":
                if light.lights:
                    emissive[sel] = _LAMP_COLOR * 3.0
                else:
                    alb[:] = (0.75, 0.75, 0.72)
            elif b.part == "cone":
                alb[np.abs(zq - hz * 0.2) < hz * 0.18] = (0.9, 0.9, 0.88)
            elif b.part == "body":
                low = zq < -hz * 0.45  # bumper / wheels band
                alb[low] = 0.07
                lamp_zone = (
                    (ax == 0)
                    & (np.abs(q[:, 1]) > hy - 0.45)
                    & (np.abs(q[:, 1]) < hy - 0.1)
                    & (zq > hz * 0.05)
                    & (zq < hz * 0.55)
                )
                front = lamp_zone & (sg > 0)
                rear = lamp_zone & (sg < 0)
                alb[front] = (0.85, 0.85, 0.8)
                alb[rear] = (0.55, 0.05, 0.04)
                if light.lights:
                    emissive[sel[front]] = (2.2, 2.1, 1.9)
                    emissive[sel[rear]] = (1.3, 0.1, 0.06)
            ambient = np.asarray(light.ambient, dtype=np.float32)
            illum = ambient * (0.75 + 0.25 * np.clip(n_map[:, 2:3], 0, 1))
            if light.sun:
                illum = illum + light.sun * 0.62 * np.clip(n_map @ _SUN, 0, 1)[:, None]
            if light.lights:
                # A mast stands under its own lamp, which does not shine on it: lamps light it only a little.
                gain = 0.6 if b.part in ("body", "cabin", "cone") else 0.12
                illum = illum + gain * self._artificial_light(p[sel], pose, lamps)[0]
            color[sel] = alb * illum
        return color + emissive

    def _shade_sky(self, d: np.ndarray, light: Lighting, skyline: bool = True) -> np.ndarray:
        elev = np.clip(d[:, 2], -1, 1)
        col = _lerp(light.sky_horizon, light.sky_zenith, np.clip(elev * 2.2, 0, 1) ** 0.7)
        if skyline:  # distant tree lines and buildings above the horizon, the same from every camera
            az = np.arctan2(d[:, 1], d[:, 0])
            hgt = 0.015 + 0.06 * value_noise(az * 9.0, np.zeros_like(az), 1.0, self._skyline_seed) ** 2
            hgt += 0.02 * (value_noise(az * 60.0, np.zeros_like(az), 1.0, self._skyline_seed + 1) > 0.6)
            under = elev < hgt
            base = np.asarray(light.fog, dtype=np.float32) * 0.72
            col[under] = base
        return col

    def _sensor(self, img: np.ndarray, light: Lighting, rng: np.random.Generator) -> np.ndarray:
        """Lens and sensor: drops, blur, vignetting, exposure jitter, shot and read noise, 8-bit quantisation."""
        h, w = img.shape[:2]
        if light.drops:
            mean = img.mean(axis=(0, 1)) * 1.15
            for _ in range(light.drops):
                cx, cy, rad = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(4, 14)
                x0, x1 = max(int(cx - 2 * rad), 0), min(int(cx + 2 * rad) + 1, w)
                y0, y1 = max(int(cy - 2 * rad), 0), min(int(cy + 2 * rad) + 1, h)
                if x0 >= x1 or y0 >= y1:
                    continue
                yy, xx = np.mgrid[y0:y1, x0:x1]
                m = 0.6 * np.exp(-((((xx - cx) ** 2 + (yy - cy) ** 2) / rad**2) ** 2))[..., None].astype(np.float32)
                img[y0:y1, x0:x1] = img[y0:y1, x0:x1] * (1 - m) + mean * m
        if light.blur_px > 0:
            im = Image.fromarray((np.clip(img, 0, 1) * 255).astype(np.uint8))
            img = np.asarray(im.filter(ImageFilter.GaussianBlur(light.blur_px)), dtype=np.float32) / 255
        img = img * _vignette(h, w) * np.float32(rng.uniform(0.93, 1.07))
        sigma = np.sqrt(light.read_noise**2 + light.shot_noise**2 * np.clip(img, 0, 1))
        # Drawn and added in float32 (no float64 copies of the image): the noise is far coarser than its resolution.
        img = img + rng.standard_normal(img.shape, dtype=np.float32) * sigma
        return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


@functools.lru_cache(maxsize=8)
def _vignette(h: int, w: int) -> np.ndarray:
    """Lens fall-off ``(h, w, 1)`` float32: 1 at the centre, 0.82 at the edge midpoints, 0.64 in the corners."""
    yy, xx = np.mgrid[0:h, 0:w]
    rr = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
    out = (1 - 0.18 * rr[..., None]).astype(np.float32)
    out.flags.writeable = False
    return out
