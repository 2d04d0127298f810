"""Step response of UAV 1's PID velocity controller on the real MuJoCo body.

Tolerances: forward speed within 2% of the command after 1.5 s (15 decisions)
and no more than 3% overshoot; yaw rate within 2% after 1.0 s; altitude within
5 cm and roll/pitch under 1 degree throughout, turning at full speed included.
"""

import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from simulator import SimConfig  # noqa: E402
from simulator.pid import PID, rotation_from_quaternion, rpy_from_quaternion  # noqa: E402
from simulator.world import World  # noqa: E402


@pytest.fixture(scope="module")
def world():
    return World(SimConfig())


def _forward_speed(state):
    yaw = state.rpy[2]
    return float(state.velocity @ np.array([math.cos(yaw), math.sin(yaw), 0.0]))


@pytest.mark.parametrize("command", [3.0, -3.0, 1.0])
def test_forward_speed_step_response(world, command):
    world.reset(np.array([-12.0, 0.0]), 0.0, np.array([20.0, 0.0]), 0.0)
    speeds = []
    for _ in range(25):
        assert world.step(command, 0.0) is None
        speeds.append(_forward_speed(world.uav_state()))
    speeds = np.array(speeds)
    assert np.all(np.abs(speeds[15:] - command) <= 0.02 * abs(command))
    assert np.max(np.abs(speeds)) <= 1.03 * abs(command)
    state = world.uav_state()
    assert abs(state.position[2] - 2.0) < 0.05 and abs(state.position[1]) < 1e-3


@pytest.mark.parametrize("command", [math.pi / 2, -0.5])
def test_yaw_rate_step_response(world, command):
    world.reset(np.array([0.0, 0.0]), 0.3, np.array([20.0, 0.0]), 0.0)
    rates = []
    for _ in range(20):
        world.step(0.0, command)
        rates.append(world.uav_state().body_rates[2])
    rates = np.array(rates)
    assert np.all(np.abs(rates[10:] - command) <= 0.02 * abs(command))
    assert np.max(np.abs(rates)) <= 1.03 * abs(command)
    assert np.hypot(*(world.uav_xy())) < 1e-3  # turning on the spot


def test_turning_at_speed_holds_altitude_and_level_attitude(world):
    world.reset(np.array([0.0, 0.0]), 0.0, np.array([20.0, 0.0]), 0.0)
    for _ in range(40):
        world.step(3.0, math.pi / 2)
        state = world.uav_state()
        assert abs(state.position[2] - 2.0) < 0.05
        assert max(abs(state.rpy[0]), abs(state.rpy[1])) < math.radians(1.0)
    assert np.linalg.norm(state.velocity[:2]) == pytest.approx(3.0, rel=0.05)


def test_attitude_recovers_from_a_tilt(world):
    world.reset(np.array([0.0, 0.0]), 0.0, np.array([20.0, 0.0]), 0.0)
    world.data.qvel[3:5] = (1.0, -1.0)  # a kick in roll and pitch rate
    for _ in range(20):
        world.step(0.0, 0.0)
    state = world.uav_state()
    assert max(abs(state.rpy[0]), abs(state.rpy[1])) < math.radians(0.5)
    assert abs(state.position[2] - 2.0) < 0.05


def test_pid_terms():
    pid = PID(kp=2.0, ki=1.0, kd=0.5, integral_limit=0.3)
    assert pid(1.0, 0.0, 0.1) == pytest.approx(2.0 + 0.1)
    assert pid(0.0, 2.0, 0.1) == pytest.approx(0.1 - 1.0)  # derivative on the measurement
    for _ in range(100):
        pid(1.0, 0.0, 0.1)
    assert pid.integral == pytest.approx(0.3)  # anti-windup clamp
    pid.reset()
    assert pid.integral == 0.0


def test_quaternion_helpers_agree():
    yaw, pitch, roll = 0.7, -0.2, 0.1
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    q = np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                  cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])
    np.testing.assert_allclose(rpy_from_quaternion(q), [roll, pitch, yaw], atol=1e-12)
    rot = rotation_from_quaternion(q)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(math.atan2(rot[1, 0], rot[0, 0]), yaw, atol=1e-12)
