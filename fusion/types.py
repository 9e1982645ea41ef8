"""Hot-path value types shared by the estimators.

Frames and units:
- navigation frame: x east / y north (or the start pose's frame), metres; heading
  ``theta`` in radians, counter-clockwise from +x (z up).
- body frame: origin at the centre of the rear axle, x forward, y left, z up.
- time: integer nanoseconds on the monotonic clock (``t_ns``); ``dt_s`` in seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fusion.errors import InvalidInputError


@dataclass(frozen=True, slots=True)
class VehicleGeometry:
    """Nominal geometry the estimators assume (the robot's config, not its truth).

    wheelbase_m: rear axle to front axle, L in the paper's Fig. 3.
    track_m: distance between the rear wheels' contact points, W in Eq. 1.
    accel_lever_arm_m: x position of the accelerometer in the body frame (the paper
        mounts it at the centre of the front axle, so it equals the wheelbase).
    track_sigma_fraction: 1 sigma tolerance of ``track_m`` as a fraction of it, the
        error model's prior on its track correction. A geometry value, not a filter
        setting: a rolling axle's track measured between tyre centre lines (or from a
        spec sheet) is good to ~1 % (the default); a skid-steer's *effective* track is
        a calibration of how its wheels scrub on one surface and is known far less
        well (its config says how well, and why).
    """

    wheelbase_m: float
    track_m: float
    accel_lever_arm_m: float
    track_sigma_fraction: float = 0.01

    def __post_init__(self) -> None:
        for name in ("wheelbase_m", "track_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise InvalidInputError(f"VehicleGeometry.{name} must be > 0, got {value!r}")
        tolerance = self.track_sigma_fraction
        if not (math.isfinite(tolerance) and 0.0 < tolerance <= 0.5):
            raise InvalidInputError(
                "VehicleGeometry.track_sigma_fraction must be in (0, 0.5], got "
                f"{tolerance!r}"
            )
        if not math.isfinite(self.accel_lever_arm_m):
            raise InvalidInputError(
                f"VehicleGeometry.accel_lever_arm_m must be finite, got {self.accel_lever_arm_m!r}"
            )


@dataclass(frozen=True, slots=True)
class SensorFrame:
    """One 100 Hz tick of physical, already-calibrated (and prefiltered) sensor data.

    d_left_m, d_right_m: rear-wheel distance increments since the previous frame, m,
        from the nominal wheel radius (encoder counts x metres per count, or a wheel
        speed x dt on a vehicle that reports speeds).
    yaw_rate_rps: gyro rate about body z, rad/s, counter-clockwise positive.
    accel_x_mps2, accel_y_mps2: specific force at the accelerometer, body x/y, m/s^2.
    *_valid: False when the HAL marked the sample invalid (stale, saturated, ...);
        an estimator then skips that sensor for this tick.
    """

    t_ns: int
    dt_s: float
    d_left_m: float
    d_right_m: float
    yaw_rate_rps: float
    accel_x_mps2: float
    accel_y_mps2: float
    wheels_valid: bool = True
    gyro_valid: bool = True
    accel_valid: bool = True

    def check(self) -> None:
        """Raise :class:`InvalidInputError` naming the first unusable field."""
        if not (math.isfinite(self.dt_s) and self.dt_s > 0.0):
            raise InvalidInputError(
                f"SensorFrame(t_ns={self.t_ns}).dt_s must be > 0, got {self.dt_s!r}"
            )
        for name in ("d_left_m", "d_right_m", "yaw_rate_rps", "accel_x_mps2", "accel_y_mps2"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise InvalidInputError(
                    f"SensorFrame(t_ns={self.t_ns}).{name} is not finite: {value!r}"
                )


@dataclass(frozen=True, slots=True)
class Pose2D:
    """A planar pose in the navigation frame: metres, radians (CCW from +x)."""

    t_ns: int
    x_m: float
    y_m: float
    theta_rad: float


def wrap_angle(angle_rad: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi
