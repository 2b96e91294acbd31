"""2D laser scans, laser sensor profiles and the laser–camera rig.

A :class:`LaserScan` is a pytree: stack scans of the same beam count with ``jax.tree.map(jnp.stack,
...)`` and ``vmap`` over them. Invalid readings (zero/error codes, out of range, NaN) are never
turned into points: they keep ``valid = False`` and every consumer honours the mask.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from . import geometry
from .errors import InputError, check_array

__all__ = [
    "LaserScan",
    "SensorProfile",
    "SICK_PLS",
    "URG_04LX",
    "PROFILES",
    "profile_named",
    "Rig",
]


class LaserScan(eqx.Module):
    """One 2D laser scan in the laser frame (x forward, y left).

    Attributes:
        ranges: (N,) ranges in metres; entries with ``valid == False`` carry no meaning (0 is used).
        valid: (N,) bool mask of usable readings.
        angle_min: bearing of beam 0 (rad, counter-clockwise from x).
        angle_increment: bearing step between beams (rad).
        timestamp: acquisition time (s); host time unless stated otherwise. Like every leaf it
            is float32 when JAX runs without x64, which resolves absolute Unix times only to about
            a minute: readers keep the exact float64 times next to the scans (e.g.
            ``CarmenLaser.ipc_timestamp``, ``ScipScan.host_time``) and batch code should use times
            relative to the start of a recording.
    """

    ranges: Float[Array, " n"]
    valid: Bool[Array, " n"]
    angle_min: Float[Array, ""]
    angle_increment: Float[Array, ""]
    timestamp: Float[Array, ""]

    @classmethod
    def from_ranges(
        cls,
        ranges,
        *,
        angle_min: float,
        angle_increment: float,
        range_min: float = 0.0,
        range_max: float = math.inf,
        timestamp: float = 0.0,
    ) -> "LaserScan":
        """Build a scan from raw ranges, masking what is not a measurement.

        A reading is valid when it is finite and ``range_min <= r <= range_max`` (strictly above 0).
        NaN/inf readings are accepted here (they are how many drivers report "no return") and
        masked, never propagated.

        Raises:
            ShapeError: ``ranges`` is not 1D.
        """
        r = check_array(ranges, "ranges", shape=(None,), finite=False)
        r = np.asarray(r, dtype=np.float64)
        if not (range_max > range_min >= 0):
            raise InputError(f"range_min/range_max: need 0 <= range_min < range_max, got {range_min}, {range_max}")
        if not (math.isfinite(angle_min) and math.isfinite(angle_increment) and angle_increment != 0):
            raise InputError("angle_min/angle_increment: must be finite and the increment non-zero")
        finite = np.isfinite(r)
        valid = finite & (r >= range_min) & (r <= range_max) & (r > 0)
        return cls(
            ranges=jnp.asarray(np.where(valid, r, 0.0)),
            valid=jnp.asarray(valid),
            angle_min=jnp.asarray(angle_min, dtype=float),
            angle_increment=jnp.asarray(angle_increment, dtype=float),
            timestamp=jnp.asarray(timestamp, dtype=float),
        )

    @property
    def n_beams(self) -> int:
        return self.ranges.shape[-1]

    def angles(self) -> Float[Array, "*batch n"]:
        """Bearing of each beam, θ_i = angle_min + i · angle_increment (rad)."""
        i = jnp.arange(self.ranges.shape[-1], dtype=self.ranges.dtype)
        return self.angle_min[..., None] + i * self.angle_increment[..., None]

    def points(self) -> Float[Array, "*batch n 2"]:
        """Cartesian points p_i = r_i (cos θ_i, sin θ_i) in the laser frame (m).

        Invalid beams give (0, 0); use :attr:`valid` to ignore them.
        """
        th = self.angles()
        r = jnp.where(self.valid, self.ranges, 0.0)
        return jnp.stack([r * jnp.cos(th), r * jnp.sin(th)], axis=-1)

    def points3d(self) -> Float[Array, "*batch n 3"]:
        """Points in the laser frame with z = 0 (the scan plane)."""
        p = self.points()
        return jnp.concatenate([p, jnp.zeros_like(p[..., :1])], axis=-1)


@dataclasses.dataclass(frozen=True, kw_only=True)
class SensorProfile:
    """Geometry and error model of a 2D laser range finder.

    The range noise is Gaussian with std ``noise_abs`` up to ``noise_knee`` metres and
    ``noise_rel · r`` beyond (the URG-04LX data sheet: ±10 mm up to 1 m, then 1 %).

    Attributes:
        name: profile name.
        n_beams: number of beams.
        angle_min: bearing of the first beam (rad).
        angle_increment: bearing step (rad).
        range_min, range_max: measurable range (m).
        noise_abs: std of the range noise below ``noise_knee`` (m).
        noise_rel: relative std beyond ``noise_knee``.
        noise_knee: range where the noise switches from absolute to relative (m).
        invalid_fraction: share of readings reported invalid (0 or an error code).
        beam_divergence: (horizontal, vertical) full beam divergence (rad), for anisotropic filling.
    """

    name: str
    n_beams: int
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    noise_abs: float
    noise_rel: float = 0.0
    noise_knee: float = math.inf
    invalid_fraction: float = 0.0
    beam_divergence: tuple[float, float] = (0.0, 0.0)

    @property
    def angle_max(self) -> float:
        return self.angle_min + (self.n_beams - 1) * self.angle_increment

    def angles(self) -> np.ndarray:
        return self.angle_min + self.angle_increment * np.arange(self.n_beams)

    def noise_std(self, r):
        """Range noise std σ(r) (m): ``noise_abs`` for r ≤ knee, else ``noise_rel · r``."""
        return jnp.where(r <= self.noise_knee, self.noise_abs, self.noise_rel * r)

    def scan(self, ranges, *, timestamp: float = 0.0) -> LaserScan:
        """Wrap raw ranges of this sensor into a :class:`LaserScan` (masking invalid readings)."""
        r = check_array(ranges, "ranges", shape=(self.n_beams,), finite=False)
        return LaserScan.from_ranges(
            r,
            angle_min=self.angle_min,
            angle_increment=self.angle_increment,
            range_min=self.range_min,
            range_max=self.range_max,
            timestamp=timestamp,
        )


SICK_PLS = SensorProfile(
    name="sick_pls",
    n_beams=181,
    angle_min=-math.pi / 2,
    angle_increment=math.radians(1.0),
    range_min=0.1,
    range_max=50.0,
    noise_abs=0.0167,
    invalid_fraction=0.0,
)
"""SICK PLS: 180° field at 1° steps (181 beams), "5 cm accuracy" (System 1's rig). The ±5 cm
accuracy figure is read as a 3σ bound on the range error, so the simulated noise is σ ≈ 1.7 cm."""

_URG_ARES = 1024
URG_04LX = SensorProfile(
    name="urg_04lx",
    n_beams=682,
    angle_min=2 * math.pi * (44 - 384) / _URG_ARES,
    angle_increment=2 * math.pi / _URG_ARES,
    range_min=0.020,
    range_max=5.600,
    noise_abs=0.010,
    noise_rel=0.01,
    noise_knee=1.0,
    invalid_fraction=0.08,
    beam_divergence=(math.atan2(0.048 - 0.010, 4.0), math.atan2(0.042 - 0.008, 4.0)),
)
"""Hokuyo URG-04LX: steps 44–725 of 1024 (0.3515625°), 20–5600 mm, ±10 mm to 1 m then 1 %,
8 % invalid readings by default (7–9 % after warm-up). Beam footprint ~10×8 mm at 1 m and
48×42 mm at 5 m (System 3's seed)."""

PROFILES = {p.name: p for p in (SICK_PLS, URG_04LX)}


def profile_named(profile: SensorProfile | str, *, what: str = "profile") -> SensorProfile:
    """``profile`` itself, or the :data:`PROFILES` entry of that name.

    Raises:
        InputError: an unknown name, or neither a name nor a :class:`SensorProfile`.
    """
    if isinstance(profile, str):
        if profile not in PROFILES:
            raise InputError(f"{what}: no sensor profile named {profile!r}; known: {sorted(PROFILES)}")
        return PROFILES[profile]
    if not isinstance(profile, SensorProfile):
        raise InputError(f"{what}: expected a SensorProfile or its name, got {type(profile).__name__}")
    return profile


class Rig(eqx.Module):
    """A laser and a camera mounted on a robot.

    Attributes:
        T_camera_laser: pose mapping laser-frame points into the camera frame,
            ``p_camera = T_camera_laser @ p_laser``.
        laser_height: height of the scan plane above the floor (m, > 0).
        mount_offset: offset (m) of the laser's optical centre from a tilt axis (System 3), 0 when the
            laser is not on a tilt unit.
    """

    T_camera_laser: geometry.SE3
    laser_height: Float[Array, ""]
    mount_offset: Float[Array, "3"]

    def __init__(self, T_camera_laser: geometry.SE3, laser_height, mount_offset=(0.0, 0.0, 0.0)):
        self.T_camera_laser = T_camera_laser
        self.laser_height = jnp.asarray(laser_height, dtype=float)
        self.mount_offset = jnp.asarray(mount_offset, dtype=float)

    def __check_init__(self):
        if not isinstance(self.T_camera_laser, geometry.SE3):
            raise InputError("T_camera_laser: expected a jaxlie SE3")

    @property
    def T_laser_camera(self) -> geometry.SE3:
        """The camera's pose in the laser frame."""
        return self.T_camera_laser.inverse()
