"""Localisation error: the pose a car *believes* it is at, next to the true pose that images and GT come from.

Real localisation error is not independent per frame: a traversal starts with an offset (the
fix it converged to), then drifts slowly, with a little jitter on top.  That is what misaligns one
traversal's map with another's, so it is what the prior has to survive.  Per traversal::

    believed(t) = true(t) + offset + walk(t) + jitter(t)        (x, y in metres; yaw in degrees)

    offset ~ N(0, offset²)           once per traversal, x, y and yaw independently
    walk   = Σ N(0, drift² · Δt)     a random walk: σ grows as drift · √(t / 1 s)
    jitter ~ N(0, jitter²)           every frame, independently

The error is added in the map frame; a yaw error turns the heading about the car's true position.
``PoseError.level(m, deg)`` is the family the evaluation reports ("0.5 m / 0.5°"): offset σ of
``m`` and ``deg``, drift of 0.05·m per √s (0.16·m after 10 s), jitter of 0.05·m.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from nmp.contract.geometry import Pose

__all__ = ["PoseError", "perturb_poses", "traversal_rng"]


class PoseError(BaseModel):
    """Magnitudes of the localisation error model (module docstring); all zero = exact poses."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    offset_m: float = Field(0.0, ge=0, description="σ of the per-traversal offset in x and y (metres)")
    offset_deg: float = Field(0.0, ge=0, description="σ of the per-traversal yaw offset (degrees)")
    drift_m: float = Field(0.0, ge=0, description="random-walk σ in x and y after 1 s (metres per √s)")
    drift_deg: float = Field(0.0, ge=0, description="random-walk σ in yaw after 1 s (degrees per √s)")
    jitter_m: float = Field(0.0, ge=0, description="σ of the independent per-frame error in x and y (metres)")
    jitter_deg: float = Field(0.0, ge=0, description="σ of the independent per-frame yaw error (degrees)")

    @classmethod
    def level(cls, metres: float, degrees: float) -> PoseError:
        """The reported family: offset ``metres`` / ``degrees``, drift and jitter a twentieth of them."""
        return cls(
            offset_m=metres,
            offset_deg=degrees,
            drift_m=0.05 * metres,
            drift_deg=0.05 * degrees,
            jitter_m=0.05 * metres,
            jitter_deg=0.05 * degrees,
        )

    @property
    def exact(self) -> bool:
        return not any(self.model_dump().values())

    @property
    def label(self) -> str:
        return "exact" if self.exact else f"{self.offset_m:g} m / {self.offset_deg:g}°"


def traversal_rng(seed: int, traversal: str) -> np.random.Generator:
    """The generator of one traversal's error: depends only on ``seed`` and the traversal's name."""
    return np.random.default_rng([seed, zlib.crc32(traversal.encode())])


def perturb_poses(
    poses: Sequence[Pose], times_s: Sequence[float], error: PoseError, rng: np.random.Generator
) -> list[Pose]:
    """The believed poses of one traversal (true ``poses`` at ``times_s`` seconds); exact ⇒ the same poses."""
    if error.exact or not poses:
        return list(poses)
    n = len(poses)
    times = np.asarray(times_s, dtype=np.float64)
    sigma = np.array([error.offset_m, error.offset_m, math.radians(error.offset_deg)])
    drift = np.array([error.drift_m, error.drift_m, math.radians(error.drift_deg)])
    jitter = np.array([error.jitter_m, error.jitter_m, math.radians(error.jitter_deg)])
    offset = rng.normal(0.0, 1.0, 3) * sigma
    dt = np.diff(times, prepend=times[0]).clip(min=0.0)
    walk = np.cumsum(rng.normal(0.0, 1.0, (n, 3)) * np.sqrt(dt)[:, None] * drift, axis=0)
    err = offset + walk + rng.normal(0.0, 1.0, (n, 3)) * jitter
    return [Pose(float(p.x + e[0]), float(p.y + e[1]), float(p.yaw + e[2])) for p, e in zip(poses, err, strict=True)]
