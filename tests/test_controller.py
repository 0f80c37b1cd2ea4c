"""End-effector controller (section 5): rigid feedthrough, parameters, typed inputs, singular and
non-finite inputs, drive limits, the first-mode input influence and bumpless switching in the
closed loop."""

from __future__ import annotations

import dataclasses
import math
import types

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from estimator_core.control.controller import (
    Controller,
    ControllerOutput,
    ControllerParameters,
    DesiredMotion,
    controller_inputs_finite,
    controller_step,
    feedthrough_inverse,
    first_mode_gamma,
    kernel_params,
    limit_and_integrate,
    make_controller_state,
    modal_damping_accelerations,
    mode_switches,
    nearest_table_entry,
    pd_demand_into,
    return_acceleration,
    rigid_feedthrough_into,
)
from estimator_core.control.filters import (
    CompensatorParameters,
    HighPassParameters,
    model_compensator,
)
from estimator_core.estimation.estimator import (
    Estimator,
    EstimatorOutput,
    first_mode_input_influence,
    rest_configuration,
)
from estimator_core.model import dynamics as model
from estimator_core.model.kinematics import (
    COND_MAX,
    KinematicsError,
    feedthrough_matrix,
    feedthrough_table,
    inverse_kinematics,
)
from estimator_core.model.modes import modal_basis
from estimator_core.motion.trajectories import default_line
from estimator_core.params import HOME_POSE, ParameterError, RigParameters
from estimator_core.tunables import (
    CONTROLLER_MODES,
    CONTROLLER_TUNABLES,
    FLAG_NONFINITE,
    FLAG_SATURATED,
    FLAG_SINGULAR,
    PAPER_GAINS,
    box,
)
from rig_emulator.loop.closedloop import ClosedLoop, ClosedLoopConfig
from rig_emulator.plant.emulator import EmulatorConfig, RigEmulator, Truth

P_BOUNDS, D_BOUNDS, K_BOUNDS = box("P"), box("D"), box("K")
RIG = RigParameters()
T = RIG.T
GEOM = (RIG.x_10, RIG.x_20, RIG.l_J, RIG.l_2, RIG.L)


def _kernel_D(s) -> tuple[np.ndarray, float]:
    D = np.full((2, 2), np.nan)
    cond = rigid_feedthrough_into(np.ascontiguousarray(s, dtype=float), *GEOM, D)
    return D, float(cond)


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def blocks():
    """A real emulator, estimator and estimate at the home pose (the controller's input)."""
    emu = RigEmulator(EmulatorConfig(), np.random.default_rng(0), ee_start=HOME_POSE)
    est = Estimator(RIG)
    est.reset(emu.measure().s)
    hold = np.zeros((3, 2))
    hold[0] = inverse_kinematics(RIG, HOME_POSE)
    for _ in range(20):
        meas, _ = emu.step(hold)
        estimate = est.step(meas.s, meas.kappa)
    return types.SimpleNamespace(emu=emu, est=est, estimate=estimate,
                                 comp=model_compensator(est.basis), hold=hold)


def _controller(blocks, mode="paper", enabled=True, table=None, **overrides):
    params = ControllerParameters.for_mode(mode, **overrides)
    return Controller(RIG, blocks.est.c, params, mode=mode, enabled=enabled,
                      compensator=blocks.comp, table=table)


def _desired(p, v=(0.0, 0.0), cmd=None) -> DesiredMotion:
    cmd = np.zeros((3, 2)) if cmd is None else np.asarray(cmd, dtype=float)
    return DesiredMotion(np.asarray(p, dtype=float), np.asarray(v, dtype=float), cmd)


# ----------------------------------------------------------------------------- feedthrough

workspace_x = st.floats(HOME_POSE[0] - 0.1, HOME_POSE[0] + 0.1, allow_nan=False)
workspace_y = st.floats(HOME_POSE[1] - 0.1, HOME_POSE[1] + 0.1, allow_nan=False)


def _check_feedthrough_at(ee) -> bool:
    """Kernel against kinematics at the drive positions of ee; False if ee is unreachable."""
    try:
        s = inverse_kinematics(RIG, np.asarray(ee, dtype=float))
    except KinematicsError:
        return False  # e.g. y > l_2 L / l_J = 0.833 m: the short link cannot reach the joint
    D, cond = _kernel_D(s)
    D_ref = feedthrough_matrix(RIG, s)
    np.testing.assert_allclose(D, D_ref, rtol=1e-12, atol=1e-13)
    assert cond == pytest.approx(np.linalg.cond(D_ref, 2), rel=1e-10)
    assert cond <= COND_MAX
    return True


@settings(max_examples=300, deadline=None)
@given(workspace_x, workspace_y)
def test_rigid_feedthrough_equals_kinematics(x, y):
    assume(_check_feedthrough_at((x, y)))


def test_rigid_feedthrough_equals_kinematics_on_a_grid():
    reached = [_check_feedthrough_at((x, y))
               for x in np.linspace(HOME_POSE[0] - 0.1, HOME_POSE[0] + 0.1, 21)
               for y in np.linspace(HOME_POSE[1] - 0.1, HOME_POSE[1] + 0.1, 21)]
    assert sum(reached) >= 250  # of 441: the grid reaches well into the workspace


def test_rigid_feedthrough_compiled_equals_uncompiled():
    s = inverse_kinematics(RIG, (0.47, 0.74))
    D1, c1 = _kernel_D(s)
    D2 = np.empty((2, 2))
    c2 = rigid_feedthrough_into.py_func(s, *GEOM, D2)
    np.testing.assert_array_equal(D1, D2)
    assert c1 == c2


@pytest.mark.parametrize("s", [
    (0.3, -0.3),  # both sleds at x = 0.1: distance 0
    (-0.3, 0.3),  # distance 1.2 m > l_J + l_2: circles do not intersect
    (0.26, -0.26),  # distance 0.08 m < l_J - l_2
    (np.nan, 0.0),
    (0.0, np.inf),
], ids=["coincident", "too-far", "too-close", "nan", "inf"])
def test_rigid_feedthrough_is_inf_without_geometry(s):
    _, cond = _kernel_D(s)
    assert cond == math.inf


def test_rigid_feedthrough_is_ill_conditioned_at_the_edge_of_the_geometry():
    # distance exactly l_J - l_2 (tangent circles, joint on the rails): the limit, cond huge
    _, cond = _kernel_D((0.25, -0.25))
    assert cond > 1e6


def test_nearest_table_entry_picks_the_nearest_pose():
    rng = np.random.default_rng(3)
    table = rng.uniform(-0.3, 0.3, (101, 2))
    for q in rng.uniform(-0.35, 0.35, (500, 2)):
        assert nearest_table_entry(table, q) == int(np.argmin(np.sum((table - q) ** 2, axis=1)))
    ts, _ = feedthrough_table(RIG, default_line())
    for j in range(ts.shape[0]):
        assert nearest_table_entry(ts, ts[j] + 1e-9) == j


# ----------------------------------------------------------------------------- the kernels
# of controller_step, one per equation group, each against an independent oracle


def _kernels(mode="paper", compensation=False, velocity_error_hz=0.0, acceleration_hz=0.0,
             **overrides):
    """Kernel parameters and a fresh state (high-passes bypassed, G_c off unless asked)."""
    hp = HighPassParameters(velocity_error_hz=velocity_error_hz, acceleration_hz=acceleration_hz)
    params = ControllerParameters.for_mode(mode, compensation=compensation, highpass=hp,
                                           **overrides)
    kp = kernel_params(params, RIG, CompensatorParameters.paper(), None,
                       mode_switches(mode, True, params))
    return kp, make_controller_state()


def _errors(rng, n):
    """n samples of (p_est, v_est, p_des, v_des) around the home pose."""
    home = np.asarray(HOME_POSE)
    return [(home + rng.normal(0, 2e-3, 2), rng.normal(0, 2e-2, 2), home + rng.normal(0, 2e-3, 2),
             rng.normal(0, 2e-2, 2)) for _ in range(n)]


def test_controller_inputs_finite():
    ok = [np.ones(2)] * 5
    assert controller_inputs_finite(*ok, 0.1, np.ones(2))
    for j in range(5):
        bad = [a.copy() for a in ok]
        bad[j][1] = np.nan
        assert not controller_inputs_finite(*bad, 0.1, np.ones(2))
    assert not controller_inputs_finite(*ok, np.inf, np.ones(2))
    assert not controller_inputs_finite(*ok, 0.1, np.array([1.0, -np.inf]))


def test_pd_demand_is_P_e_plus_D_e_dot():
    """(18) with the high-pass bypassed and G_c off: u = P e + D e' exactly."""
    kp, cs = _kernels(P=12.0, D=7.0)
    u = np.empty(2)
    for p_est, v_est, p_des, v_des in _errors(np.random.default_rng(1), 20):
        pd_demand_into(kp, cs, p_est, v_est, p_des, v_des, u)
        np.testing.assert_array_equal(u, 12.0 * (p_des - p_est) + 7.0 * (v_des - v_est))


def test_pd_demand_with_highpass_and_compensation_equals_lfilter():
    """The velocity-error high-pass and G_c (19) on the PD signals, sample by sample, against
    scipy.signal.lfilter of the same (Tustin) sections over the whole sequence."""
    import scipy.signal as ss

    from estimator_core.control.filters import compensator_coefficients, highpass_coefficients

    kp, cs = _kernels(compensation=True, velocity_error_hz=0.5, P=10.0, D=10.0)
    samples = _errors(np.random.default_rng(2), 400)
    u = np.empty((len(samples), 2))
    for k, (p_est, v_est, p_des, v_des) in enumerate(samples):
        pd_demand_into(kp, cs, p_est, v_est, p_des, v_des, u[k])
    e = np.array([p_des - p_est for p_est, _, p_des, _ in samples])
    ve = np.array([v_des - v_est for _, v_est, _, v_des in samples])
    hp = highpass_coefficients(0.5, T)
    gc = compensator_coefficients(CompensatorParameters.paper(), T)
    ed = ss.lfilter(hp[:2], [1.0, hp[2]], ve, axis=0)
    ref = ss.lfilter(gc[:3], [1.0, *gc[3:]], 10.0 * e + 10.0 * ed, axis=0)
    np.testing.assert_allclose(u, ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())


@pytest.mark.parametrize("ee", [HOME_POSE, (HOME_POSE[0] + 0.06, HOME_POSE[1] - 0.05),
                                (HOME_POSE[0] - 0.08, HOME_POSE[1] - 0.03)])
def test_pd_through_the_feedthrough_inverse_equals_a_numpy_solve(ee):
    """a_pd = D_r^{-1} u of (17)-(18) against numpy.linalg.solve of kinematics' D_r."""
    s = inverse_kinematics(RIG, ee)
    D, cond = _kernel_D(s)
    D_ref = feedthrough_matrix(RIG, s)
    kp, cs = _kernels(P=15.0, D=9.0)
    u = np.empty(2)
    for p_est, v_est, p_des, v_des in _errors(np.random.default_rng(3), 20):
        pd_demand_into(kp, cs, p_est, v_est, p_des, v_des, u)
        a0, a1, singular = feedthrough_inverse(D, cond, COND_MAX, u)
        assert not singular
        np.testing.assert_allclose([a0, a1], np.linalg.solve(D_ref, u), rtol=1e-10,
                                   atol=1e-13 * np.abs(u).max())


@pytest.mark.parametrize("cond", [COND_MAX * 1.01, math.inf, math.nan])
def test_feedthrough_inverse_refuses_an_ill_conditioned_D_r(cond):
    D = feedthrough_matrix(RIG, inverse_kinematics(RIG, HOME_POSE))
    assert feedthrough_inverse(D, cond, COND_MAX, np.array([1.0, -2.0])) == (0.0, 0.0, True)


def test_modal_damping_adds_K_with_the_least_end_effector_motion():
    """gamma^T a = -K xi' (the loop adds K to 2 zeta_1 omega_1), and a is the solution of
    min |D_r a| subject to that: the KKT system solved by numpy as the oracle."""
    D, cond = _kernel_D(inverse_kinematics(RIG, HOME_POSE))
    K, xi_dot = 6.0, 0.02
    c = -K * xi_dot
    for gamma in (np.array([0.8, -1.3]), np.array([-0.2, 0.05]), np.array([1.0, 1.0])):
        a = np.array(modal_damping_accelerations(D, cond, COND_MAX, gamma, xi_dot, K))
        assert gamma @ a == pytest.approx(c, rel=1e-12)
        kkt = np.block([[2.0 * D.T @ D, gamma[:, None]], [gamma[None, :], np.zeros((1, 1))]])
        a_ref = np.linalg.solve(kkt, np.array([0.0, 0.0, c]))[:2]
        np.testing.assert_allclose(a, a_ref, rtol=1e-9)
        # ill-conditioned D_r: along gamma itself, same modal effect
        along = modal_damping_accelerations(D, math.inf, COND_MAX, gamma, xi_dot, K)
        np.testing.assert_allclose(along, c * gamma / (gamma @ gamma), rtol=1e-12)
    assert modal_damping_accelerations(D, cond, COND_MAX, np.zeros(2), xi_dot, K) == (0.0, 0.0)


def test_limit_and_integrate_is_the_exact_solution_for_a_constant_acceleration():
    """s_c, s_c' after n samples of a constant a_c equal the closed form s0 + v0 t + a t^2 / 2,
    v0 + a t (no limit acting)."""
    corr = np.zeros((3, 2))
    corr[0] = [0.01, -0.02]
    corr[1] = [0.05, 0.1]
    s0, v0 = corr[0].copy(), corr[1].copy()
    a = np.array([0.7, -1.1])
    n = 400
    cmd = np.zeros((3, 2))
    for _ in range(n):
        for i in range(2):
            assert not limit_and_integrate(corr, i, a[i], T, RIG.a_max, RIG.v_max, RIG.stroke,
                                           cmd)
    t = n * T
    np.testing.assert_allclose(corr[0], s0 + v0 * t + 0.5 * a * t * t, rtol=1e-12)
    np.testing.assert_allclose(corr[1], v0 + a * t, rtol=1e-12)
    np.testing.assert_array_equal(corr[2], a)


def test_limit_and_integrate_keeps_the_total_command_within_the_drive_limits():
    lim = (T, RIG.a_max, RIG.v_max, RIG.stroke)
    # acceleration: the feedforward leaves 1 m/s^2 of drive 0's limit
    cmd = np.zeros((3, 2))
    cmd[2, 0] = RIG.a_max - 1.0
    corr = np.zeros((3, 2))
    assert limit_and_integrate(corr, 0, 5.0, *lim, cmd)
    assert corr[2, 0] == 1.0 and corr[1, 0] == T and corr[0, 0] == 0.5 * T * T
    assert not limit_and_integrate(corr, 0, -5.0, *lim, cmd)  # the other side is free
    # velocity: drive 1 is at v_max already
    cmd = np.zeros((3, 2))
    cmd[1, 1] = RIG.v_max
    corr = np.zeros((3, 2))
    assert limit_and_integrate(corr, 1, 1.0, *lim, cmd)
    assert corr[1, 1] == 0.0 and corr[2, 1] == 1.0
    # stroke: drive 0 at its end; the position is held and the velocity set to zero
    cmd = np.zeros((3, 2))
    cmd[0, 0] = RIG.stroke
    corr = np.zeros((3, 2))
    corr[1, 0] = 0.01
    assert limit_and_integrate(corr, 0, 1.0, *lim, cmd)
    assert corr[0, 0] == 0.0 and corr[1, 0] == 0.0


@pytest.mark.parametrize("f_r", [0.5, 2.0])
def test_the_return_law_settles_to_1_percent_after_6_64_over_w_r(f_r):
    """The critically damped return a_c = -w_r^2 s_c - 2 w_r s_c' integrated exactly: the
    closed form R (1 + w_r t) e^{-w_r t} of a start from rest, and |s_c| <= 1 % R from
    t = 6.64 / w_r on (the last crossing within two samples of the continuous one, 6.638)."""
    wr = 2.0 * math.pi * f_r
    R = 0.02
    corr = np.zeros((3, 2))
    corr[0] = [R, -R]
    n = int(round(10.0 / wr / T))
    s = np.empty((n + 1, 2))
    s[0] = corr[0]
    cmd = np.zeros((3, 2))
    for k in range(n):
        for i in range(2):
            a = return_acceleration(wr, corr[0, i], corr[1, i])
            assert not limit_and_integrate(corr, i, a, T, RIG.a_max, RIG.v_max, RIG.stroke, cmd)
        s[k + 1] = corr[0]
    t = np.arange(n + 1) * T
    closed = R * (1.0 + wr * t) * np.exp(-wr * t)
    np.testing.assert_allclose(s[:, 0], closed, rtol=0, atol=1e-3 * R)
    np.testing.assert_array_equal(s[:, 1], -s[:, 0])
    last_above = t[np.nonzero(np.abs(s[:, 0]) > 0.01 * R)[0][-1]]
    assert abs(last_above - 6.638 / wr) <= 2 * T
    assert np.all(np.abs(s[t >= 6.64 / wr, 0]) <= 0.01 * R)


@pytest.mark.parametrize("mode", ["paper", "paper+damping"])
def test_controller_step_first_sample_is_D_r_inverse_of_the_pd_demand(mode):
    """controller_step composed from the kernels: from rest, filters bypassed, G_c off and
    no modal velocity, the first correction is a_c = D_r^{-1} (P e + D e') (numpy solve),
    integrated over one sample."""
    kp, cs = _kernels(mode, P=10.0, D=10.0)
    s = inverse_kinematics(RIG, HOME_POSE)
    (p_est, v_est, p_des, v_des), = _errors(np.random.default_rng(4), 1)
    flags = controller_step(kp, cs, p_est, v_est, p_des, v_des, s, 0.0, np.array([0.3, -0.4]),
                            np.zeros((3, 2)))
    assert flags == 0
    a = np.linalg.solve(feedthrough_matrix(RIG, s), 10.0 * (p_des - p_est)
                        + 10.0 * (v_des - v_est))
    np.testing.assert_allclose(cs.corr[2], a, rtol=1e-10)
    np.testing.assert_allclose(cs.corr[1], T * a, rtol=1e-10)
    np.testing.assert_allclose(cs.corr[0], 0.5 * T * T * a, rtol=1e-10)


# ----------------------------------------------------------------------------- parameters

NOT_NUMBERS = ["5", None, True, False, [5.0], complex(1.0, 0.0)]
NON_FINITE = [math.nan, math.inf, -math.inf]
RETURN_BOUNDS = (0.05, 5.0)  # Hz, documented range of the return frequency
UNIT = {name: t.unit for name, t in CONTROLLER_TUNABLES.items()}


def _range(bounds) -> str:
    return f"[{bounds[0]:g}, {bounds[1]:g}]"


def _outside(bounds) -> list[float]:
    lo, hi = bounds
    return [lo - 1e-3 * max(1.0, abs(lo)), hi + 1e-3 * max(1.0, abs(hi)), -1.0, 1e9]


_FLAGS = [f.name for f in dataclasses.fields(ControllerParameters)
          if f.name in ("compensation", "explore")]
BAD_VALUES = (
    [("P", v, ("P", _range(P_BOUNDS), UNIT["P"])) for v in
     [*_outside(P_BOUNDS), 0.0, *NON_FINITE, *NOT_NUMBERS]]
    + [("D", v, ("D", _range(D_BOUNDS), UNIT["D"])) for v in
       [*_outside(D_BOUNDS), 0.0, *NON_FINITE, *NOT_NUMBERS]]
    + [("K", v, ("K", _range(K_BOUNDS), UNIT["K"])) for v in
       [*_outside(K_BOUNDS), *NON_FINITE, *NOT_NUMBERS]]
    + [("return_frequency_hz", v, ("return_frequency_hz", _range(RETURN_BOUNDS), "Hz")) for v in
       [*_outside(RETURN_BOUNDS), 0.0, *NON_FINITE, *NOT_NUMBERS]]
    + [("feedthrough", v, ("feedthrough", "'exact'", "'table'")) for v in
       ["Exact", "", "tables", None, 1, ["exact"]]]
    + [(flag, v, (flag, "True or False")) for flag in _FLAGS for v in [1, 0, "True", None, 1.0]]
)


@pytest.mark.parametrize("name,value,needles", BAD_VALUES,
                         ids=[f"{n}={v!r}" for n, v, _ in BAD_VALUES])
def test_parameters_refuse_out_of_range_values(name, value, needles):
    with pytest.raises(ParameterError) as err:
        ControllerParameters(**{name: value})
    msg = str(err.value)
    for needle in needles:
        assert needle in msg, f"{needle!r} missing from {msg!r}"


@pytest.mark.parametrize("name,value", [("compensator", "paper"), ("highpass", {}),
                                        ("cond_max", 1.0), ("cond_max", math.nan),
                                        ("cond_max", "100")])
def test_parameters_refuse_other_wrong_fields(name, value):
    with pytest.raises(ParameterError, match=name.split("_")[0]):
        ControllerParameters(**{name: value})


@pytest.mark.parametrize("name,bounds", [("P", P_BOUNDS), ("D", D_BOUNDS), ("K", K_BOUNDS),
                                         ("return_frequency_hz", RETURN_BOUNDS)])
def test_parameters_accept_the_bounds_and_numpy_numbers(name, bounds):
    for v in (*bounds, np.float64(bounds[1]), np.int64(math.ceil(bounds[0]))):
        p = ControllerParameters(**{name: v})
        assert type(getattr(p, name)) is float
        assert getattr(p, name) == float(v)


def test_explore_widens_only_P_and_D():
    assert "explore" in _FLAGS, "ControllerParameters has lost its explore flag"
    p = ControllerParameters(P=100.0, D=150.0, explore=True)
    assert (p.P, p.D) == (100.0, 150.0)
    for bad in (dict(P=0.0), dict(D=0.0), dict(P=-1.0), dict(D=1e4), dict(P=math.nan),
                dict(K=K_BOUNDS[1] + 1.0), dict(return_frequency_hz=0.0)):
        with pytest.raises(ParameterError):
            ControllerParameters(explore=True, **bad)
    with pytest.raises(ParameterError):
        ControllerParameters(P=100.0)  # outside the validated set without explore


def test_parameters_are_frozen():
    p = ControllerParameters()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.P = 100.0  # type: ignore[misc]
    with pytest.raises(ParameterError):
        dataclasses.replace(p, P=-1.0)


def test_for_mode_defaults():
    assert set(CONTROLLER_MODES) == {"off", "paper", "damping", "paper+damping"}
    paper = ControllerParameters.for_mode("paper")
    # the paper's P; its D 20 self-excites on this rig (issue 10), so the box's largest D
    assert (paper.P, paper.D) == (5.0, D_BOUNDS[1]) and D_BOUNDS[1] < 20.0
    own = ControllerParameters.for_mode("paper", D=20.0, allow_unstable=True)
    assert (own.P, own.D) == PAPER_GAINS and own.warning is not None
    both = ControllerParameters.for_mode("paper+damping")
    assert (both.P, both.D, both.K) == (10.0, 10.0, 6.0)
    assert ControllerParameters.for_mode("damping").K == 6.0
    assert ControllerParameters.for_mode("off").K == 6.0
    for p in (paper, both):
        assert p.compensation is True and p.feedthrough == "exact"
        assert p.return_frequency_hz == 0.5 and p.cond_max == COND_MAX
    tuned = ControllerParameters.for_mode("paper+damping", K=2.0)
    assert (tuned.P, tuned.D, tuned.K) == (10.0, 10.0, 2.0)
    with pytest.raises(ParameterError, match="mode"):
        ControllerParameters.for_mode("pid")
    with pytest.raises(ParameterError, match="P"):
        ControllerParameters.for_mode("paper", P=-1.0)


@pytest.mark.parametrize("f_hz", [0.05, 0.5, 5.0])
def test_tau_off_is_the_one_percent_time_of_the_critically_damped_return(f_hz):
    p = ControllerParameters(return_frequency_hz=f_hz)
    w = 2 * math.pi * f_hz
    assert p.tau_off == pytest.approx(6.638 / w, rel=1e-12)
    x = w * p.tau_off  # s_c(t) / s_c(0) = (1 + w t) exp(-w t) from rest
    assert (1 + x) * math.exp(-x) == pytest.approx(0.01, rel=1e-3)
    assert ControllerParameters().tau_off == pytest.approx(2.1129, abs=1e-4)


# ----------------------------------------------------------------------------- typed inputs


def test_step_takes_the_estimate_and_refuses_the_truth(blocks):
    ctl = _controller(blocks)
    truth = blocks.emu.truth()
    assert isinstance(truth, Truth)
    desired = _desired(np.asarray(HOME_POSE) + 0.001, cmd=blocks.hold)
    with pytest.raises(TypeError, match="EstimatorOutput"):
        ctl.step(truth, desired)
    with pytest.raises(TypeError):
        ctl.step(np.asarray(truth.ee), desired)
    with pytest.raises(TypeError):
        ctl.step(tuple(blocks.estimate), desired)  # same fields, not the estimator's type
    with pytest.raises(TypeError, match="DesiredMotion"):
        ctl.step(blocks.estimate, (desired.position, desired.velocity, desired.next_command))
    assert not ctl.state.corr.any()  # the refused calls did not touch the state
    out = ctl.step(blocks.estimate, desired)
    assert isinstance(blocks.estimate, EstimatorOutput)
    assert isinstance(out, ControllerOutput)
    assert np.all(np.isfinite(out.correction)) and out.flags == 0
    assert out.correction[2].any()  # a 1 mm error gives a correction
    with pytest.raises(TypeError):
        Controller(RIG, blocks.est.c, {"P": 5.0}, compensator=blocks.comp)


# ----------------------------------------------------------------------------- singular D_r


def _singular_poses() -> list[np.ndarray]:
    d_direct = RIG.l_J + RIG.l_2 - 1e-7  # links almost collinear on the rails
    d_inverse = math.sqrt(RIG.l_J ** 2 - RIG.l_2 ** 2)  # short link vertical
    base = RIG.x_20 - RIG.x_10
    return [np.array([-0.25, d_direct - base - 0.25]), np.array([0.1, d_inverse - base + 0.1]),
            np.array([0.3, -0.3]), np.array([-0.3, 0.3]), np.array([np.nan, 0.0])]


@pytest.mark.parametrize("k", range(5), ids=["direct", "inverse", "coincident", "too-far", "nan"])
def test_singular_feedthrough_is_flagged_and_not_inverted(blocks, k):
    s = _singular_poses()[k]
    _, cond = _kernel_D(s)
    assert not cond <= COND_MAX
    if np.all(np.isfinite(s)):
        with pytest.raises(KinematicsError):
            feedthrough_matrix(RIG, s)
    estimate = blocks.estimate._replace(drives=np.column_stack([s, np.zeros((2, 2))]))
    ctl = _controller(blocks, "paper")
    desired = _desired(blocks.estimate.ee + np.array([0.01, -0.01]), (0.05, 0.05),
                       cmd=blocks.hold)
    # a non-finite drive estimate is flagged as a non-finite input, a finite singular pose as
    # singular; neither is inverted
    expected = FLAG_SINGULAR if np.all(np.isfinite(s)) else FLAG_NONFINITE
    for _ in range(50):
        out = ctl.step(estimate, desired)
        assert out.flags & expected
        assert np.all(np.isfinite(out.correction))
        assert not out.correction.any()  # no PD correction through a singular D_r
    assert np.all(np.isfinite(ctl.state.gc)) and np.all(np.isfinite(ctl.state.hp_acc))
    regular = _controller(blocks, "paper")
    out = regular.step(blocks.estimate, desired)
    assert not out.flags & FLAG_SINGULAR and out.correction[2].any()


def test_cond_max_is_the_singularity_threshold(blocks):
    # a pose with 5 < cond(D_r) < 100 along the line from home towards the direct singularity
    home = inverse_kinematics(RIG, HOME_POSE)
    for t in np.linspace(0.0, 1.0, 2001):
        s = home + t * (_singular_poses()[0] - home)
        _, cond = _kernel_D(s)
        if cond > 5.0:
            break
    assert 5.0 < cond < COND_MAX
    estimate = blocks.estimate._replace(drives=np.column_stack([s, np.zeros((2, 2))]))
    desired = _desired(blocks.estimate.ee + 0.001, cmd=blocks.hold)
    below = _controller(blocks, "paper", cond_max=0.99 * cond).step(estimate, desired)
    above = _controller(blocks, "paper", cond_max=1.01 * cond).step(estimate, desired)
    assert below.flags & FLAG_SINGULAR and not below.correction.any()
    assert not above.flags & FLAG_SINGULAR and above.correction[2].any()


def test_table_feedthrough_equals_exact_at_the_table_poses(blocks):
    table = feedthrough_table(RIG, default_line())
    j = 0  # the table's first pose is the line's start = home
    estimate = blocks.estimate._replace(
        drives=np.column_stack([table[0][j], np.zeros((2, 2))]))
    desired = _desired(blocks.estimate.ee + 0.002, (0.01, 0.0), cmd=blocks.hold)
    exact = _controller(blocks, "paper")
    tab = _controller(blocks, "paper", table=table, feedthrough="table")
    for _ in range(20):
        a, b = exact.step(estimate, desired), tab.step(estimate, desired)
        np.testing.assert_allclose(b.correction, a.correction, rtol=1e-12, atol=1e-18)
        assert a.flags == b.flags == 0


# ----------------------------------------------------------------------------- non-finite input


@pytest.mark.parametrize("field", ["ee", "ee_vel", "qd", "q"])
def test_non_finite_estimate_is_flagged_and_the_controller_continues(blocks, field):
    """One NaN sample of the estimate: the corrections stay finite, the sample is flagged, and
    from the next finite sample on the controller works as before (no latched NaN)."""
    ctl = _controller(blocks, "paper+damping")
    ref = _controller(blocks, "paper+damping")
    desired = _desired(blocks.estimate.ee + np.array([0.002, -0.001]), cmd=blocks.hold)
    bad_value = np.full_like(np.asarray(getattr(blocks.estimate, field), dtype=float), np.nan)
    bad = blocks.estimate._replace(**{field: bad_value})
    flags, corr, corr_ref = [], [], []
    for k in range(2000):
        out = ctl.step(bad if k == 100 else blocks.estimate, desired)
        flags.append(out.flags)
        corr.append(out.correction)
        corr_ref.append(ref.step(blocks.estimate, desired).correction)
    flags, corr, corr_ref = np.array(flags), np.array(corr), np.array(corr_ref)
    assert np.all(np.isfinite(corr))
    if field in ("ee", "ee_vel"):
        assert flags[100] & FLAG_NONFINITE
    assert not np.any(flags[102:] & FLAG_NONFINITE), (
        f"FLAG_NONFINITE latched: set in {np.count_nonzero(flags[101:] & FLAG_NONFINITE)} of "
        f"{flags.size - 101} finite samples after the NaN")
    for name in ("gc", "hp_vel", "hp_acc", "corr"):
        assert np.all(np.isfinite(getattr(ctl.state, name))), f"state {name} holds NaN"
    # still controlling: the correction keeps responding like the undisturbed controller
    assert np.abs(corr[-1, 2]).max() > 0.0
    np.testing.assert_allclose(corr[-1, 0], corr_ref[-1, 0], rtol=0.2,
                               atol=0.2 * np.abs(corr_ref[-1, 0]).max())


# ----------------------------------------------------------------------------- drive limits


@pytest.mark.parametrize("cmd", [
    np.zeros((3, 2)),
    np.array([[0.28, -0.28], [1.8, -1.8], [25.0, -25.0]]),
    np.array([[-0.29, 0.1], [-1.9, 0.5], [-29.0, 10.0]]),
], ids=["at-rest", "near-limits", "mixed"])
def test_huge_error_is_saturated_within_stroke_and_drive_limits(blocks, cmd):
    ctl = _controller(blocks, "paper+damping", P=P_BOUNDS[1], D=D_BOUNDS[1], K=K_BOUNDS[1])
    estimate = blocks.estimate._replace(ee_vel=np.array([5.0, -5.0]))
    desired = _desired(blocks.estimate.ee + np.array([1.0, -1.0]), cmd=cmd)
    flags = 0
    for _ in range(4000):
        out = ctl.step(estimate, desired)
        flags |= out.flags
        total = cmd + out.correction
        assert np.all(np.abs(total[0]) <= RIG.stroke + 1e-12)
        assert np.all(np.abs(total[1]) <= RIG.v_max + 1e-12)
        assert np.all(np.abs(total[2]) <= RIG.a_max + 1e-12)
    assert flags & FLAG_SATURATED
    assert not flags & FLAG_NONFINITE


@pytest.mark.parametrize("acceleration_hz", [HighPassParameters().acceleration_hz, 0.0],
                         ids=["default-highpass", "highpass-bypassed"])
def test_corrections_return_to_zero_after_saturation(blocks, acceleration_hz):
    """Saturate the corrections (stroke reached), then switch off: the return law must bring
    s_c back to zero (the high-pass on a_c must not leave an offset behind the clipping)."""
    ctl = _controller(blocks, "paper",
                      highpass=HighPassParameters(acceleration_hz=acceleration_hz))
    desired = _desired(blocks.estimate.ee + np.array([0.5, -0.5]), cmd=blocks.hold)
    sat = 0
    for _ in range(int(0.5 / T)):
        sat |= ctl.step(blocks.estimate, desired).flags
    assert sat & FLAG_SATURATED
    start = np.abs(ctl.state.corr[0]).max()
    ctl.set_switches("paper", False)
    est, gamma = blocks.estimate, first_mode_gamma(blocks.estimate.q, blocks.est.c)
    args = (est.ee, est.ee_vel, desired.position, desired.velocity,
            np.ascontiguousarray(est.drives[:, 0]), float(est.qd[2]), gamma, blocks.hold)
    for _ in range(int(30.0 / T)):  # the block's own kernel, without the Python wrapper
        controller_step(ctl.kernel, ctl.state, *args)
    sc = ctl.state.corr[0]
    assert np.abs(sc).max() <= 0.01 * start, (
        f"s_c = {sc} m 30 s after switching off from |s_c| = {start:.3f} m "
        f"(tau_off = {ctl.params.tau_off:.2f} s)")


@pytest.mark.parametrize("acceleration_hz", [HighPassParameters().acceleration_hz, 0.0],
                         ids=["default-highpass", "highpass-bypassed"])
def test_return_from_a_quasi_static_correction_takes_tau_off(blocks, acceleration_hz):
    """The documented return: from s_c = x0, s_c' = 0 (quasi-static, filter states at rest)
    |s_c| <= 1 % x0 from tau_off on (1 ms for the sampling) and |s_c'| <= 1 % w_r x0; the
    bypassed case isolates the high-pass on a_c as the cause of a miss."""
    ctl = _controller(blocks, "paper", enabled=False,
                      highpass=HighPassParameters(acceleration_hz=acceleration_hz))
    x0 = np.array([0.004, -0.003])
    ctl.state.corr[0] = x0
    tau = ctl.params.tau_off
    w_r = 2 * math.pi * ctl.params.return_frequency_hz
    z, s = np.zeros(2), blocks.estimate.drives[:, 0].copy()
    gamma = np.array([0.1, 0.4])
    n = int(math.ceil((tau + 10.0) / T))
    X, V = np.empty((n, 2)), np.empty((n, 2))
    for k in range(n):
        controller_step(ctl.kernel, ctl.state, z, z, z, z, s, 0.0, gamma, np.zeros((3, 2)))
        X[k], V[k] = ctl.state.corr[0], ctl.state.corr[1]
    j0 = int(math.ceil((tau + 1e-3) / T)) - 1
    xs = np.abs(X).max(axis=1) / np.abs(x0).max()
    t_1pct = (np.nonzero(xs > 0.01)[0][-1] + 1) * T
    print(f"\nreturn from rest, a_c high-pass {acceleration_hz} Hz: 1 % after {t_1pct:.4f} s "
          f"(tau_off {tau:.4f} s); at tau_off |s_c| = {100 * xs[j0]:.3f} %")
    assert xs[j0:].max() <= 0.01
    assert np.abs(V[j0:]).max() <= 0.01 * w_r * np.abs(x0).max()
    assert xs[-1] <= 1e-6


# ----------------------------------------------------------------------------- first mode


@pytest.mark.parametrize("n_modes", [1, 3])
@pytest.mark.parametrize("ee", [HOME_POSE, (0.55, 0.70), (0.32, 0.78)])
def test_first_mode_gamma_matches_finite_differences(n_modes, ee):
    c = modal_basis(RIG, "pinned", n_modes).constants
    s0 = inverse_kinematics(RIG, ee)
    q, qd = rest_configuration(RIG, c, s0)
    assert np.max(np.abs(model.constraints(q, s0, c))) < 1e-12
    gamma = first_mode_gamma(q, c)
    sdd0 = np.array([0.7, -1.3])
    h = 1e-2
    fd = np.empty(2)
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        qp, _ = model.accelerations_prescribed(q, qd, sdd0 + e, c)
        qm, _ = model.accelerations_prescribed(q, qd, sdd0 - e, c)
        fd[j] = (qp[2] - qm[2]) / (2 * h)
    np.testing.assert_allclose(gamma, fd, rtol=1e-7, atol=1e-9 * np.abs(fd).max())
    assert np.abs(gamma).max() > 0.05  # the drives do excite the first mode
    # the closed loop's kernel evaluates the same expression
    Qc, Jc, Rc = model.tangent_basis(q, c)
    M = model.mass_matrix(q, c)
    f, m = q.size, q.size - 2
    Ainv = np.linalg.inv(Jc.T @ M @ Jc)
    g2 = np.empty(2)
    first_mode_input_influence(q, Jc, Qc, Rc, Ainv, c, np.empty((f, f)), np.empty((f, 2)),
                               np.empty((f, 2)), np.empty((m, 2)), g2)
    np.testing.assert_allclose(g2, gamma, rtol=1e-10, atol=1e-12 * np.abs(gamma).max())


# ----------------------------------------------------------------------------- switching


ON_SEARCH_S = 8.0  # longest on-phase in the hold while looking for the switch-off state
AFTER_OFF_S = 10.0  # the "no drift" window after tau_off
ON_AGAIN_S = 2.0
N_TOGGLES = 1000


def _state_scale(corr: np.ndarray, w_r: float) -> float:
    """R = max(|s_c|, |s_c'| / w_r) over both drives: the size of a correction state in m."""
    return max(float(np.abs(corr[0]).max()), float(np.abs(corr[1]).max()) / w_r)


def _documented_return_peaks(corr: np.ndarray, w_r: float, tau: float) -> tuple[float, float]:
    """max |s_c| / R and max |s_c'| / (w_r R) over [tau, tau + 10 s] of the documented
    critically damped return s_c'' = -w_r^2 s_c - 2 w_r s_c' from the state ``corr``."""
    t = np.linspace(tau, tau + AFTER_OFF_S, 4001)[:, None]
    x0, v0 = corr[0][None], corr[1][None]
    b = v0 + w_r * x0
    e = np.exp(-w_r * t)
    R = _state_scale(corr, w_r)
    return (float(np.abs((x0 + b * t) * e).max()) / R,
            float(np.abs((v0 - w_r * b * t) * e).max()) / (w_r * R))


@pytest.fixture(scope="module")
def switching():
    """The default line closed loop, 'paper+damping', switched at 1000 random samples of the
    trajectory; then on in the hold until the corrections are in a state from which the
    documented return law reaches 1 % within tau_off, off for tau_off + 10 s, on again."""
    line = default_line()
    params = ControllerParameters.for_mode("paper+damping")
    w_r = 2 * math.pi * params.return_frequency_hz
    loop = ClosedLoop(ClosedLoopConfig(controller=params, mode="paper+damping"),
                      np.random.default_rng(0), tuple(line.start_point))
    loop.start(line)
    n_traj = loop.feedforward.t.size - 1
    rng = np.random.default_rng(2017)
    toggles = np.sort(rng.choice(np.arange(1, n_traj), N_TOGGLES, replace=False))
    corr, flags, enabled = [np.zeros((1, 3, 2))], [np.zeros(1, dtype=np.int64)], [True]
    k, on = 0, True

    def run(n):
        _, _, c, _, _ = loop.advance(int(n))
        corr.append(c.corr)
        flags.append(c.flags)
        enabled.extend([on] * int(n))
        return c.corr[-1]

    for idx in [*toggles, n_traj]:
        if idx > k:
            run(idx - k)
            k = idx
        if idx < n_traj:
            on = not on
            loop.set_controller(on)
    on = True
    loop.set_controller(True)
    last = run(round(0.5 / T))
    for _ in range(round(ON_SEARCH_S / T)):
        xr, vr = _documented_return_peaks(last, w_r, params.tau_off)
        if np.abs(last[0]).max() >= 1e-3 and xr <= 0.01 and vr <= 0.01:
            break
        last = run(1)
    k_off = sum(a.shape[0] for a in corr) - 1  # index of the last correction while on
    on = False
    loop.set_controller(False)
    run(int(math.ceil((params.tau_off + AFTER_OFF_S) / T)) + 8)
    filters_after_off = (loop.state.gc.copy(), loop.state.hp_vel.copy())
    k_on = sum(a.shape[0] for a in corr) - 1
    on = True
    loop.set_controller(True)
    run(round(ON_AGAIN_S / T))
    return types.SimpleNamespace(loop=loop, params=params, w_r=w_r, toggles=toggles,
                                 n_traj=n_traj, corr=np.concatenate(corr),
                                 flags=np.concatenate(flags), enabled=np.array(enabled),
                                 k_off=k_off, k_on=k_on, filters_after_off=filters_after_off)


def test_switching_is_smooth_at_every_sample(switching):
    C, flags = switching.corr, switching.flags
    assert np.count_nonzero(np.diff(switching.enabled.astype(int))) >= N_TOGGLES
    assert np.all(np.isfinite(C))
    assert not np.any(flags & (FLAG_NONFINITE | FLAG_SINGULAR))
    dsc = np.abs(np.diff(C[:, 0], axis=0))
    dvc = np.abs(np.diff(C[:, 1], axis=0))
    print(f"\nswitching: max |ds_c| = {dsc.max():.3e} m (limit {RIG.v_max * T:.1e}), "
          f"max |ds_c'| = {dvc.max():.3e} m/s (limit {RIG.a_max * T:.1e}), "
          f"max |s_c| = {np.abs(C[:, 0]).max() * 1e3:.2f} mm")
    assert dsc.max() <= RIG.v_max * T
    assert dvc.max() <= RIG.a_max * T
    # no reset anywhere: every sample continues the integration of its own a_c
    unclipped = (flags[1:] & FLAG_SATURATED) == 0
    pred_v = C[:-1, 1] + T * C[1:, 2]
    pred_s = C[:-1, 0] + T * C[:-1, 1] + 0.5 * T * T * C[1:, 2]
    scale_v = np.abs(C[:, 1]).max()
    scale_s = np.abs(C[:, 0]).max()
    assert np.abs(C[1:, 1] - pred_v)[unclipped].max() <= 1e-12 * scale_v
    assert np.abs(C[1:, 0] - pred_s)[unclipped].max() <= 1e-12 * scale_s


def test_switching_on_continues_from_the_current_corrections(switching):
    C, en = switching.corr, switching.enabled
    ons = np.nonzero(~en[:-1] & en[1:])[0] + 1  # first sample of each on-phase
    assert ons.size >= N_TOGGLES // 2
    big = ons[np.abs(C[ons - 1, 0]).max(axis=1) > 1e-3]
    assert big.size > 10  # switch-ons while the corrections were substantial
    for k in big:
        assert np.abs(C[k, 0] - C[k - 1, 0]).max() <= RIG.v_max * T
        assert np.abs(C[k, 1] - C[k - 1, 1]).max() <= RIG.a_max * T
    # the filters ran while off, the controller acts again after the last switch-on
    gc, hp_vel = switching.filters_after_off
    assert np.all(np.isfinite(gc)) and np.abs(gc).max() > 0.0
    assert np.all(np.isfinite(hp_vel))
    after = C[switching.k_on + 1:]
    assert np.abs(after[:, 2]).max() > 0.0
    assert np.abs(after[-1, 0]).max() > 100 * np.abs(C[switching.k_on, 0]).max()


def test_corrections_return_within_tau_off_and_do_not_drift(switching):
    """Switched off (and kept off) in the closed loop: with R = max(|s_c|, |s_c'| / w_r) at
    switch-off, |s_c| <= 1 % R and |s_c'| <= 1 % w_r R from tau_off on and for 10 s more.
    The switch-off state is one from which the documented law meets this (from an arbitrary
    state the critically damped law needs up to 1.1 tau_off)."""
    C, k_off, tau, w_r = switching.corr, switching.k_off, switching.params.tau_off, switching.w_r
    state = C[k_off]
    R = _state_scale(state, w_r)
    xr, vr = _documented_return_peaks(state, w_r, tau)
    assert np.abs(state[0]).max() >= 1e-3, "no switch-off state found in the hold"
    assert xr <= 0.01 and vr <= 0.01
    assert not switching.enabled[k_off + 1:switching.k_on + 1].any()
    j0 = k_off + int(math.ceil((tau + 1e-3) / T))  # 1 ms for the sampling of the return law
    j1 = k_off + int(math.ceil((tau + AFTER_OFF_S) / T))
    assert j1 <= switching.k_on
    sc = np.abs(C[j0:j1 + 1, 0]).max() / R
    vc = np.abs(C[j0:j1 + 1, 1]).max() / (w_r * R)
    xs = np.abs(C[k_off + 1:switching.k_on + 1, 0]).max(axis=1) / R
    t_1pct = (np.nonzero(xs > 0.01)[0][-1] + 1) * T
    print(f"\nswitch-off at t = {k_off * T:.4f} s, s_c = {state[0] * 1e3} mm, "
          f"s_c' = {state[1] * 1e3} mm/s, R = {R * 1e3:.3f} mm; tau_off = {tau:.3f} s, "
          f"|s_c| <= 1 % R after {t_1pct:.3f} s; from tau_off on max |s_c| = {100 * sc:.3f} % R "
          f"(documented law {100 * xr:.3f} %), max |s_c'| = {100 * vc:.3f} % w_r R "
          f"(documented law {100 * vr:.3f} %)")
    assert sc <= 0.01
    assert vc <= 0.01
    assert np.abs(C[j1, 0]).max() <= 1e-6 * R  # no drift: still converging to zero


def test_invalid_parameters_leave_the_running_loop_unchanged(switching):
    loop = switching.loop
    before = [a.copy() for a in loop.controller_kernel_params]
    state = [a.copy() for a in loop.state]
    with pytest.raises(ParameterError) as err:
        loop.set_parameters(ControllerParameters(P=-1))
    assert "P" in str(err.value) and _range(P_BOUNDS) in str(err.value)
    with pytest.raises(ParameterError):
        loop.set_controller("yes")  # type: ignore[arg-type]
    with pytest.raises(ParameterError):
        loop.set_controller(True, mode="pid")
    for old, new in zip(before, loop.controller_kernel_params, strict=True):
        np.testing.assert_array_equal(old, new)
    for old, new in zip(state, loop.state, strict=True):
        np.testing.assert_array_equal(old, new)
    assert loop.params is switching.params and loop.mode == "paper+damping" and loop.enabled


def test_set_parameters_refuses_unvalidated_objects(switching):
    """Only a (validated) ControllerParameters may reach the kernel: a look-alike object with
    P = -1 must be refused, the loop unchanged."""
    loop = switching.loop
    before = [a.copy() for a in loop.controller_kernel_params]
    fake = types.SimpleNamespace(**{f.name: getattr(switching.params, f.name)
                                    for f in dataclasses.fields(ControllerParameters)})
    fake.P = -1.0
    with pytest.raises((TypeError, ParameterError)):
        loop.set_parameters(fake)  # type: ignore[arg-type]
    for old, new in zip(before, loop.controller_kernel_params, strict=True):
        np.testing.assert_array_equal(old, new)
