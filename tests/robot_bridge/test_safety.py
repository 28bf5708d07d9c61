"""The safety layer: whatever the policy outputs (NaN, 1e30, wild orientations), every command
it lets through is within the limits; checked by limits computed here, independently of
safety.violations, and by violations itself."""

import math

import numpy as np
import pytest

pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from skillmemo.protocol.arm import quat_to_matrix, rotvec_to_quat, topdown_rotvec, yaw_tilt
from skillmemo.robot_bridge.safety import SafetyFilter, SafetyLimits, violations

DT = 1.0 / 125.0
START = np.r_[0.45, 0.0, 0.25, topdown_rotvec(0.2)]
# slack for float64 round-off on metre- and radian-scale numbers after a few matrix products
TOL_M, TOL_RAD = 1e-9, 1e-6

wild = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                 st.floats(min_value=-3.0, max_value=3.0), st.sampled_from([0.0, 1e30, -1e30, math.nan]))
targets = st.lists(st.one_of(st.none(), st.lists(wild, min_size=6, max_size=6)), min_size=1, max_size=40)


def _rot_angle(rv_a, rv_b) -> float:
    ma, mb = quat_to_matrix(rotvec_to_quat(rv_a)), quat_to_matrix(rotvec_to_quat(rv_b))
    c = (np.trace(mb @ ma.T) - 1.0) / 2.0
    return math.acos(max(-1.0, min(1.0, c)))


def _check(prev, cmd, lim):
    assert cmd.shape == (6,) and np.isfinite(cmd).all()
    assert (cmd[:3] >= lim.lo - TOL_M).all() and (cmd[:3] <= lim.hi + TOL_M).all()
    assert cmd[2] >= lim.z_floor - TOL_M
    assert np.linalg.norm(cmd[:3] - prev[:3]) <= lim.speed * DT + TOL_M
    assert _rot_angle(prev[3:], cmd[3:]) <= lim.rot_speed * DT + TOL_RAD
    yaw, tilt = yaw_tilt(cmd[3:])
    assert tilt <= lim.max_tilt + TOL_RAD and abs(yaw) <= lim.yaw_limit + TOL_RAD


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seq=targets, scale=st.sampled_from([1.0, 0.25]), yaw_limit=st.sampled_from([math.pi, 1.0]))
def test_every_command_within_limits(seq, scale, yaw_limit):
    lim = SafetyLimits(speed_scale=scale, yaw_limit=yaw_limit)
    f = SafetyFilter(lim, START)
    for t in seq:
        prev = f.prev_pose.copy()
        cmd = f.step(None if t is None else np.asarray(t, dtype=np.float64), DT)
        _check(prev, cmd, lim)
        assert violations(prev, cmd, lim, DT) == []


near_topdown = st.builds(lambda yaw, d: np.r_[0.5, 0.0, 0.2, topdown_rotvec(yaw)] + np.r_[0, 0, 0, d],
                         st.floats(-3.3, 3.3), st.lists(st.floats(-0.05, 0.05), min_size=3, max_size=3))


@settings(max_examples=100, deadline=None)
@given(start_yaw=st.sampled_from([0.0, math.pi, -math.pi + 1e-9, 0.3]), seq=st.lists(near_topdown, min_size=1, max_size=30))
def test_top_down_orientations_at_a_half_turn(start_yaw, seq):
    """Every top-down tool orientation is a half turn (rotation vector of norm pi), where the
    rotation-vector conversions are ill conditioned: targets around there stay within limits."""
    lim = SafetyLimits()
    f = SafetyFilter(lim, np.r_[0.45, 0.0, 0.25, topdown_rotvec(start_yaw)])
    for t in seq:
        for _ in range(3):
            prev = f.prev_pose.copy()
            cmd = f.step(t, DT)
            _check(prev, cmd, lim)


def test_the_benchmarks_half_turn_case():
    """Found by bench_robot: a command near yaw 0 (rotation vector about (pi, 0.31, 0)) broke rot_speed."""
    lim = SafetyLimits()
    f = SafetyFilter(lim, np.r_[0.64, 0.0126, 0.118, 3.1262, 0.3100, 0.0])
    for yaw in np.linspace(-0.2, 0.2, 41):
        prev = f.prev_pose.copy()
        _check(prev, f.step(np.r_[0.64, 0.0126, 0.118, topdown_rotvec(yaw)], DT), lim)


@settings(max_examples=30, deadline=None)
@given(goals=st.lists(st.tuples(st.floats(0.2, 0.8), st.floats(-0.45, 0.45), st.floats(0.0, 0.35),
                                st.floats(-3.2, 3.2), st.floats(0.0, 1.2)), min_size=1, max_size=5))
def test_acceleration_cap_holds_off_the_boundary(goals):
    """Reachable goals inside the box: speed changes by at most max_acc*dt per cycle, except on
    the cycles the filter counts as acc_overridden."""
    lim = SafetyLimits()
    f = SafetyFilter(lim, START)
    v_prev = np.zeros(3)
    for x, y, z, yaw, tilt in goals:
        rv = topdown_rotvec(yaw)
        for _ in range(40):
            prev = f.prev_pose.copy()
            over = f.counts["acc_overridden"]
            cmd = f.step(np.r_[x, y, z, rv], DT)
            v = (cmd[:3] - prev[:3]) / DT
            if f.counts["acc_overridden"] == over:
                assert np.linalg.norm(v - v_prev) <= lim.acc * DT + 1e-6
            v_prev = v


def test_nan_target_holds_and_is_counted():
    f = SafetyFilter(SafetyLimits(), START)
    cmd = f.step(np.array([np.nan, 0, 0, 0, 0, 0]), DT)
    assert np.allclose(cmd[:3], START[:3]) and _rot_angle(cmd[3:], START[3:]) < 1e-9 and f.counts["rejected"] == 1


def test_target_reached_within_limits():
    lim = SafetyLimits()
    f = SafetyFilter(lim, START)
    goal = np.r_[0.55, 0.1, 0.15, topdown_rotvec(0.5)]
    for _ in range(int(3.0 / DT)):  # 0.17 m at 0.25 m/s and 0.3 rad at 0.16 rad/s: under 3 s
        cmd = f.step(goal, DT)
    assert np.allclose(cmd[:3], goal[:3], atol=1e-4)
    assert _rot_angle(cmd[3:], goal[3:]) < 1e-3


def test_speed_scale_slows_everything():
    lim = SafetyLimits(speed_scale=0.25)
    f = SafetyFilter(lim, START)
    cmd = f.step(np.r_[0.8, 0.0, 0.25, START[3:]], DT)
    assert np.linalg.norm(cmd[:3] - START[:3]) <= 0.25 * 0.25 * DT + TOL_M


def test_limits_config_errors_name_the_field():
    with pytest.raises(ValueError, match="SafetyLimits.max_speed"):
        SafetyLimits(max_speed=5.0)
    with pytest.raises(ValueError, match="SafetyLimits.z_floor"):
        SafetyLimits(z_floor=-1.0)
    with pytest.raises(ValueError, match="workspace_hi"):
        SafetyLimits(workspace_hi=(0.1, 0.45, 0.35))


def test_rotation_conversions_hold_at_a_half_turn():
    """matrix -> quaternion -> matrix is exact to round-off for rotations within 1e-12..1e-3 rad of
    a half turn (the first version lost the axis' signs there; bench_robot's run found it)."""
    from skillmemo.protocol.arm import matrix_to_quat
    from skillmemo.robot_bridge.safety import angle_between

    rng = np.random.default_rng(0)
    for _ in range(2000):
        ax = rng.normal(size=3)
        ax /= np.linalg.norm(ax)
        rv = ax * (math.pi - 10 ** rng.uniform(-12, -3))
        m = quat_to_matrix(rotvec_to_quat(rv))
        np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(m)), m, atol=1e-9)
        assert angle_between(rv, rv) < 1e-7


def _acc_steps(f, lim, seq):
    """Step ``f`` through ``seq``; (largest translation acceleration / cap, largest rotation
    acceleration / cap) over the commands, from the commands alone."""
    v_prev, w_prev = np.zeros(3), np.zeros(3)
    worst_v = worst_w = 0.0
    for t in seq:
        prev = f.prev_pose.copy()
        cmd = f.step(None if t is None else np.asarray(t, dtype=np.float64), DT)
        _check(prev, cmd, lim)
        v = (cmd[:3] - prev[:3]) / DT
        worst_v = max(worst_v, float(np.linalg.norm(v - v_prev)) / (lim.acc * DT))
        v_prev = v
    return worst_v


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seq=targets, scale=st.sampled_from([1.0, 0.25]))
def test_translation_acceleration_cap_holds_for_hostile_targets(seq, scale):
    """Whatever the targets (NaN, 1e30, far outside the box, reversing every cycle), no command
    changes the TCP velocity by more than max_acc*dt: the filter slows near the box so that
    braking fits, and the box clip never has to stop it (issue 29: 4.2 against 1.5 m/s^2)."""
    lim = SafetyLimits(speed_scale=scale)
    f = SafetyFilter(lim, START)
    # each target held for a while, so the arm reaches speed and meets the walls
    held = [t for t in seq for _ in range(25)]
    assert _acc_steps(f, lim, held) <= 1.0 + 1e-6
    assert f.counts["acc_overridden"] == 0


def test_braking_at_full_speed_into_every_wall():
    """Full speed at each face of the box, then the target flips: within the cap all the way."""
    lim = SafetyLimits()
    f = SafetyFilter(lim, START)
    lo, hi = np.asarray(lim.lo), np.asarray(lim.hi)
    rv = START[3:]
    seq = []
    for axis in range(3):
        for far, back in ((hi, lo), (lo, hi)):
            g = START[:3].copy()
            g[axis] = far[axis] + 5.0 * (far[axis] - START[axis])  # far outside: clipped onto the face
            seq += [np.r_[g, rv]] * 400
            b = START[:3].copy()
            b[axis] = back[axis]
            seq += [np.r_[b, rv]] * 3  # a sudden reversal at the wall
    assert _acc_steps(f, lim, seq) <= 1.0 + 1e-6
    assert f.counts["acc_overridden"] == 0 and f.counts["slowed_boundary"] > 0
