"""Resampling without overshoot, limit checks, refusals before the first frame, stop/resume moves."""

import math

import can
import numpy as np
import pytest

from sewtwin.drivers.bus import open_bus
from sewtwin.drivers.protocols.cia402 import Cia402Protocol
from sewtwin.drivers.protocols.dbc import DbcProtocol
from sewtwin.drivers.safety import (JointLimits, approach, limit_violations, resample, resample_poses,
                            stop_ramp)
from sewtwin.drivers.streamer import StreamConfig, Streamer
from sewtwin.drivers.testing import sine_trajectory
from sewtwin.errors import ConfigError, SafetyError


def test_pchip_resampling_never_leaves_the_bracketing_samples():
    rng = np.random.default_rng(1234)
    for _ in range(20):
        n = int(rng.integers(3, 30))
        t = np.cumsum(rng.uniform(0.01, 0.2, n))
        q = rng.normal(size=(n, 3)).cumsum(axis=0)
        s, v = resample(t, q, 1 / 250, ease=False)
        assert s[0] == t[0] and s[-1] == t[-1]
        assert np.allclose(v[0], q[0]) and np.allclose(v[-1], q[-1])
        k = np.clip(np.searchsorted(t, s, side="right") - 1, 0, n - 2)
        lo = np.minimum(q[k], q[k + 1]) - 1e-12
        hi = np.maximum(q[k], q[k + 1]) + 1e-12
        assert np.all((v >= lo) & (v <= hi))


def test_resampling_passes_through_every_sample_time():
    rng = np.random.default_rng(1234)
    t = np.arange(0, 1.0001, 0.1)
    q = rng.normal(size=(len(t), 2))
    s, v = resample(t, q, 0.002, ease=False)
    for i, ti in enumerate(t):
        j = int(np.argmin(np.abs(s - ti)))
        assert abs(s[j] - ti) < 1e-9 and np.allclose(v[j], q[i])


def test_ease_starts_and_ends_at_rest_on_the_same_path():
    t = np.linspace(0, 1, 11)
    q = np.column_stack([t, 0.5 * t])                 # constant velocity: moving at both ends
    lim = np.array([10.0, 10.0])
    s, v = resample(t, q, 0.004, acceleration=lim)
    assert np.allclose(v[0], q[0]) and np.allclose(v[-1], q[-1])
    vel = np.diff(v, axis=0) / 0.004
    assert np.all(np.abs(vel[0]) < 0.02) and np.all(np.abs(vel[-1]) < 0.02)
    assert np.all(np.diff(v[:, 0]) >= -1e-12)         # never goes backwards
    acc = np.diff(vel, axis=0) / 0.004
    assert np.max(np.abs(acc)) <= 10.0


def test_pose_resampling_keeps_unit_continuous_quaternions():
    traj = sine_trajectory(1.0)
    s, p = resample_poses(traj.t, np.hstack([traj.p_world, traj.q_world]), 0.004)
    assert np.allclose(np.linalg.norm(p[:, 3:], axis=1), 1.0)
    assert np.all(np.sum(p[1:, 3:] * p[:-1, 3:], axis=1) > 0)


def test_limit_violations_name_joint_sample_and_kind():
    lim = JointLimits([-1, -1], [1, 1], [2, 2], [10, 10], names=("a", "b"))
    q = np.zeros((10, 2))
    q[5:, 1] = 1.5
    bad = limit_violations(q, 0.01, lim)
    assert any("b sample 5" in b and "position" in b for b in bad)
    assert any("velocity" in b for b in bad) and any("acceleration" in b for b in bad)
    assert limit_violations(np.zeros((5, 2)), 0.01, lim) == []


def _listen(channel):
    return can.Bus(interface="virtual", channel=channel, receive_own_messages=False)


def _streamer(channel, proto=None, limits=None, **cfg):
    bus = open_bus("virtual", channel)
    return bus, Streamer(bus, proto or DbcProtocol(6), limits, StreamConfig(**cfg))


def test_joint_limit_violation_is_refused_before_the_first_frame():
    traj = sine_trajectory(2.0, amplitude=0.15)
    lim = JointLimits(np.full(6, -0.1), np.full(6, 0.1), np.full(6, 2.0), np.full(6, 10.0))
    with _listen("safety-refuse") as ear:
        bus, st = _streamer("safety-refuse", limits=lim)
        with bus:
            with pytest.raises(SafetyError) as err:
                st.prepare(traj)
        assert "refused before the first frame" in str(err.value) and "position" in str(err.value)
        assert ear.recv(timeout=0.05) is None
        assert st.frames_sent == 0


def test_too_fast_trajectory_violates_velocity_limit():
    traj = sine_trajectory(0.5, amplitude=0.8)
    bus, st = _streamer("safety-fast")
    with bus, pytest.raises(SafetyError, match="velocity|acceleration"):
        st.prepare(traj)


def test_bus_load_above_70_percent_is_refused():
    traj = sine_trajectory(2.0)
    bus, st = _streamer("safety-load", Cia402Protocol(6), rate_hz=1000.0)
    with bus:
        assert st.bus_load() > 0.7
        with pytest.raises(SafetyError, match="bus load"):
            st.prepare(traj)
        # The same set at 250 Hz fits (about 37 %).
        st.config = StreamConfig(rate_hz=250.0)
        assert st.prepare(traj).bus_load < 0.7


def test_nan_and_wrong_joint_count_are_clear_errors():
    traj = sine_trajectory(1.0)
    bus, st = _streamer("safety-nan")
    with bus:
        q = traj.joints.copy()
        q[3, 2] = np.nan
        with pytest.raises(ConfigError, match="sample 3 is not finite"):
            st.prepare(traj.with_joints(q))
        with pytest.raises(ConfigError, match="5 joint columns"):
            st.prepare(traj.with_joints(traj.joints[:, :5]))
        with pytest.raises(ConfigError, match="no joint columns"):
            st.prepare(sine_trajectory(1.0).__class__(**{**traj.__dict__, "joints": None}))
        assert st.frames_sent == 0


def test_malformed_trajectory_file_is_a_clear_error(tmp_path):
    from sewtwin.errors import TrajectoryFileError
    from sewtwin.trajectory import Trajectory

    path = tmp_path / "bad.csv"
    sine_trajectory(1.0).write(path)
    lines = path.read_text().splitlines()
    lines[3] = lines[3].replace(lines[3].split(",")[0], "abc", 1)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(TrajectoryFileError, match="expected a number"):
        Trajectory.read(path)


def test_limits_yaml_and_urdf(tmp_path):
    y = tmp_path / "lim.yaml"
    y.write_text("joints:\n"
                 "  - {name: j1, lower_rad: -1, upper_rad: 1, max_velocity_rad_s: 2, max_acceleration_rad_s2: 5}\n"
                 "  - {name: j2, lower_rad: -2, upper_rad: 2, max_velocity_rad_s: 3, max_acceleration_rad_s2: 6}\n")
    lim = JointLimits.from_yaml(y)
    assert lim.names == ("j1", "j2") and lim.acceleration.tolist() == [5, 6]
    y.write_text("joints:\n  - {name: j1, lower_rad: -1, upper_rad: one}\n")
    with pytest.raises(ConfigError, match=r"joints\[0\]\.upper_rad"):
        JointLimits.from_yaml(y)
    u = tmp_path / "a.urdf"
    u.write_text('<robot name="r"><link name="a"/><link name="b"/><link name="c"/>'
                 '<joint name="j1" type="revolute"><parent link="a"/><child link="b"/>'
                 '<limit lower="-1.5" upper="1.5" velocity="3" effort="1"/></joint>'
                 '<joint name="f" type="fixed"><parent link="b"/><child link="c"/></joint></robot>')
    lim = JointLimits.from_urdf(u, acceleration=7.0)
    assert lim.names == ("j1",) and lim.upper[0] == 1.5 and lim.velocity[0] == 3
    assert lim.acceleration[0] == 7.0


def test_stop_ramp_reaches_rest_within_acceleration_limits():
    rng = np.random.default_rng(1234)
    for _ in range(20):
        v = rng.uniform(-2, 2, 6)
        a = rng.uniform(5, 20, 6)
        q0 = rng.uniform(-1, 1, 6)
        ramp = stop_ramp(q0, v, 0.004, a, 1000)
        path = np.vstack([q0 - v * 0.004, q0, ramp])
        vel = np.diff(path, axis=0) / 0.004
        assert np.allclose(vel[-1], 0, atol=1e-9)
        acc = np.diff(vel, axis=0) / 0.004
        assert np.all(np.abs(acc) <= a * (1 + 1e-9))
        assert len(ramp) == math.ceil(np.max(np.abs(v) / (a * 0.004)) - 1e-9)


def test_approach_joins_the_plan_state_without_a_jump():
    rng = np.random.default_rng(1234)
    lim = JointLimits.default(3)
    P = 0.004
    for _ in range(10):
        q0 = rng.uniform(-0.5, 0.5, 3)
        q1 = rng.uniform(-0.5, 0.5, 3)
        v1 = rng.uniform(-0.3, 0.3, 3)
        move = approach(q0, q1, v1, np.zeros(3), P, lim)
        # Continue along the plan's straight line after q1 with velocity v1.
        after = q1 + v1 * P * np.arange(0, 4)[:, None]
        full = np.vstack([q0, move, after])
        assert limit_violations(full, P, lim) == []
        assert np.allclose((after[1] - after[0]) / P, v1)
        assert np.max(np.abs(move[0] - q0)) < 1e-3


def test_retime_slows_down_locally_until_within_limits_without_overshoot():
    from sewtwin.drivers.safety import retime

    # A corner: joint 1 reverses sharply after a short last interval (as at a seam junction).
    t = np.array([0.0, 0.1, 0.2, 0.3, 0.3126, 0.4126, 0.5126, 0.7])
    q1 = np.array([0.0, 0.0, 0.03, 0.09, 0.096, 0.06, 0.03, 0.03])
    q = np.column_stack([q1, 0.5 * q1])
    lim = JointLimits(np.full(2, -1.0), np.full(2, 1.0), np.full(2, 2.0), np.full(2, 10.0))
    P = 0.004
    _, plain = resample(t, q, P, acceleration=lim.acceleration)
    assert limit_violations(plain, P, lim)                     # refused as planned
    s, qr, speed = retime(t, q, P, lim)
    assert limit_violations(qr, P, lim) == []
    assert len(qr) > len(plain) and np.all(speed <= 1 + 1e-12) and speed.min() < 0.9
    assert np.all(np.diff(s) >= -1e-12) and s[0] == t[0] and np.isclose(s[-1], t[-1])
    k = np.clip(np.searchsorted(t, s, side="right") - 1, 0, len(t) - 2)
    lo = np.minimum(q[k], q[k + 1]) - 1e-9
    hi = np.maximum(q[k], q[k + 1]) + 1e-9
    assert np.all((qr >= lo) & (qr <= hi))                     # same path, no overshoot
    assert np.allclose(qr[-1], q[-1]) and np.allclose(qr[0], q[0])
