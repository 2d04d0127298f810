"""PID velocity controller of UAV 1 (pure: numpy only, no MuJoCo).

The paper: "a PID controller generates the moment and the force exerted on the
agent to track the velocity commands". Commands are forward speed (m/s, along
the heading in the horizontal plane) and yaw rate (rad/s). The same controller
also holds the altitude, cancels sideways drift and keeps the attitude level.
Every loop outputs an acceleration that is scaled by mass or inertia, so the
gains are independent of the vehicle's size.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

GRAVITY_MPS2 = 9.81


@dataclass
class PID:
    """One PID loop. The derivative acts on the measurement (no kick on set-point steps)."""

    kp: float
    ki: float = 0.0
    kd: float = 0.0
    integral_limit: float = math.inf
    integrate_within: float = math.inf  # integrate only while |error| is below this
    integral: float = 0.0

    def reset(self) -> None:
        self.integral = 0.0

    def __call__(self, error: float, measurement_rate: float, dt: float) -> float:
        """Control output for `error` (set-point minus measurement) and the measurement's rate."""
        # Conditional integration: large transients do not wind the integral
        # up, so set-point steps settle without the slow integral overshoot.
        if abs(error) < self.integrate_within:
            self.integral = min(max(self.integral + error * dt, -self.integral_limit),
                                self.integral_limit)
        return self.kp * error + self.ki * self.integral - self.kd * measurement_rate


@dataclass(frozen=True)
class RigidBodyState:
    """The 12-dim state: world position and velocity, roll-pitch-yaw, body angular rates."""

    position: np.ndarray  # (3,) m, world frame
    velocity: np.ndarray  # (3,) m/s, world frame
    rpy: np.ndarray  # (3,) rad: roll, pitch, yaw (ZYX)
    body_rates: np.ndarray  # (3,) rad/s: p, q, r about the body axes

    def vector(self) -> np.ndarray:
        return np.concatenate([self.position, self.velocity, self.rpy, self.body_rates]).astype(
            np.float32
        )


def _gains_factory() -> dict[str, PID]:
    # Time constants ~0.25 s (speed), ~0.12 s (yaw rate); altitude and attitude
    # are critically damped second-order loops. All stable at dt = 1/60 s.
    return {
        "forward": PID(kp=4.0, ki=2.0, integral_limit=1.0, integrate_within=0.1),
        "lateral": PID(kp=4.0, ki=2.0, integral_limit=1.0, integrate_within=0.1),
        "altitude": PID(kp=16.0, ki=4.0, kd=8.0, integral_limit=0.5, integrate_within=0.1),
        "yaw_rate": PID(kp=8.0, ki=4.0, integral_limit=0.5, integrate_within=0.1),
        "roll": PID(kp=36.0, ki=0.0, kd=12.0),
        "pitch": PID(kp=36.0, ki=0.0, kd=12.0),
    }


@dataclass
class VelocityController:
    """Turns (forward speed, yaw rate) commands into a world-frame force and moment.

    Runs at every physics step, so it works on plain floats (numpy's per-call
    overhead on 3-vectors would cost more than the physics).
    """

    mass_kg: float
    inertia_kgm2: tuple[float, float, float]  # principal moments about the body axes
    altitude_m: float
    loops: dict[str, PID] = field(default_factory=_gains_factory)

    def reset(self) -> None:
        for loop in self.loops.values():
            loop.reset()

    def __call__(self, qpos: Sequence[float], qvel: Sequence[float], forward_mps: float,
                 yaw_rate_rad_s: float, dt: float) -> tuple[list[float], list[float]]:
        """Force (N) and moment (N m), both in the world frame, for one physics step.

        `qpos` = (x, y, z, qw, qx, qy, qz) and `qvel` = (vx, vy, vz world; p, q, r
        body) of the free joint, as MuJoCo stores them.
        """
        _, _, z, qw, qx, qy, qz = qpos
        vx, vy, vz, p, q, r = qvel
        roll, pitch, yaw = _rpy(qw, qx, qy, qz)
        cos_yaw, sin_yaw = math.cos(yaw), math.sin(yaw)
        v_forward = vx * cos_yaw + vy * sin_yaw
        v_left = -vx * sin_yaw + vy * cos_yaw
        loops = self.loops
        # Horizontal loops act on velocity (kd = 0: its rate is an acceleration).
        # The set-points live in the turning heading frame: feed forward the
        # rotating-frame terms (centripetal r * v_forward) so turns track too.
        a_forward = loops["forward"](forward_mps - v_forward, 0.0, dt) - r * v_left
        a_left = loops["lateral"](-v_left, 0.0, dt) + r * v_forward
        a_up = loops["altitude"](self.altitude_m - z, vz, dt)
        m = self.mass_kg
        force = [m * (a_forward * cos_yaw - a_left * sin_yaw),
                 m * (a_forward * sin_yaw + a_left * cos_yaw),
                 m * (GRAVITY_MPS2 + a_up)]
        ix, iy, iz = self.inertia_kgm2
        tau = (ix * loops["roll"](-roll, p, dt),
               iy * loops["pitch"](-pitch, q, dt),
               iz * loops["yaw_rate"](yaw_rate_rad_s - r, 0.0, dt))
        rot = _rotation(qw, qx, qy, qz)
        moment = [rot[0] * tau[0] + rot[1] * tau[1] + rot[2] * tau[2],
                  rot[3] * tau[0] + rot[4] * tau[1] + rot[5] * tau[2],
                  rot[6] * tau[0] + rot[7] * tau[1] + rot[8] * tau[2]]
        return force, moment


def _rpy(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def _rotation(w: float, x: float, y: float, z: float) -> tuple[float, ...]:
    """Row-major body-to-world rotation matrix of a unit quaternion."""
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


def rpy_from_quaternion(q: Sequence[float]) -> np.ndarray:
    """Roll, pitch, yaw (ZYX convention, rad) of a unit quaternion (w, x, y, z)."""
    return np.array(_rpy(*(float(v) for v in q)))


def rotation_from_quaternion(q: Sequence[float]) -> np.ndarray:
    """Body-to-world rotation matrix (3x3) of a unit quaternion (w, x, y, z)."""
    return np.array(_rotation(*(float(v) for v in q))).reshape(3, 3)
