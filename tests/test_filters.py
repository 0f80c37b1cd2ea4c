"""Controller filters (section 5, eq. (19), Fig. 6) against scipy.signal's bilinear transform,
frequency responses and lfilter.

Accuracy near the compensator's notch is limited by the coefficients, not by the design: at
T = 0.25 ms the z-domain numerator nearly vanishes at e^{j w1 T} (a double near-root at z = 1),
so a rounding of the float64 coefficients by half an ulp moves the response there by ~1e-9
relative (scipy's own coefficients are off by 1.3e-9). Tolerances are therefore stated as
multiples of that conditioning, eps * (sum |b_i| / |N(z)| + sum |a_i| / |D(z)|).
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import scipy.signal as ss
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator_core._jit import njit_borrowing
from estimator_core.control.filters import (
    CompensatorParameters,
    HighPassParameters,
    biquad_reset_to_dc,
    biquad_step,
    compensator_coefficients,
    first_order_reset_to_dc,
    first_order_step,
    highpass_coefficients,
    model_compensator,
    tustin_biquad,
    tustin_first_order,
)
from estimator_core.params import ParameterError, RigParameters

EPS = np.finfo(float).eps
T_RIG = RigParameters().T  # 0.25 ms
PAPER = CompensatorParameters.paper()


def _response(coef, w, T):
    """Digital frequency response of [b0, b1, b2, a1, a2] or [b0, b1, a1] at w (rad/s), and
    its rounding conditioning."""
    coef = np.asarray(coef)
    b, a = (coef[:3], coef[3:]) if coef.size == 5 else (coef[:2], coef[2:])
    a = np.concatenate([[1.0], a])
    zi = np.exp(-1j * np.asarray(w, dtype=float) * T)
    N = sum(bk * zi**k for k, bk in enumerate(b))
    D = sum(ak * zi**k for k, ak in enumerate(a))
    cond = EPS * (np.abs(b).sum() / np.abs(N) + np.abs(a).sum() / np.abs(D))
    return N / D, cond


def _K(p: CompensatorParameters, T):
    return p.omega1 / math.tan(p.omega1 * T / 2) if p.prewarp else 2.0 / T


def _run(step, coef, state, x):
    return np.array([step(coef, state, xi) for xi in x])


def _stable_quadratic(a1, a2):
    """Jury: both roots of z^2 + a1 z + a2 strictly inside the unit circle."""
    return abs(a2) < 1.0 and abs(a1) < 1.0 + a2


# ---------------------------------------------------------------------------------------------
# compensator G_c, eq. (19)


@pytest.mark.parametrize("T", [T_RIG, 1e-3, 1e-2])
@pytest.mark.parametrize("prewarp", [True, False])
def test_compensator_response_is_the_analog_one_at_the_warped_frequency(T, prewarp):
    p = CompensatorParameters(246.1, 0.228, prewarp=prewarp)
    coef = compensator_coefficients(p, T)
    b, a = p.analog()
    K = _K(p, T)
    w = np.append(np.geomspace(0.05, 0.999 * math.pi / T, 1500), p.omega1)
    Hd, cond = _response(coef, w, T)
    _, Ha = ss.freqs(b, a, worN=K * np.tan(w * T / 2))
    rel = np.abs(Hd - Ha) / np.abs(Ha)
    assert np.all(rel <= 8 * cond + 1e-13), np.max(rel / cond)
    assert np.max(rel) < 1e-8
    # the warping is real: against the unwarped frequency the response differs at high w
    _, Ha_unwarped = ss.freqs(b, a, worN=w)
    assert np.abs(Hd[-300:-1] - Ha_unwarped[-300:-1]).max() > 1e-3


@pytest.mark.parametrize("T", [1e-3, 2e-3])
def test_prewarped_notch_depth_is_exact_at_omega1(T):
    coef = compensator_coefficients(PAPER, T)
    b, a = PAPER.analog()
    Hd, _ = _response(coef, [PAPER.omega1], T)
    _, Ha = ss.freqs(b, a, worN=[PAPER.omega1])
    assert abs(Hd[0] - Ha[0]) / abs(Ha[0]) < 1e-9
    # the depth of the inverse mode: |G_c(j w1)| = 2 z1 / w1 * |1 / filter(j w1)|
    w1 = PAPER.omega1
    expected = (PAPER.two_zeta1_omega1 / w1) / abs(np.polyval(a, 1j * w1))
    assert abs(Hd[0]) == pytest.approx(expected, rel=1e-9)


def test_notch_at_omega1_at_the_rig_sample_time_is_within_coefficient_rounding():
    coef = compensator_coefficients(PAPER, T_RIG)
    b, a = PAPER.analog()
    Hd, cond = _response(coef, [PAPER.omega1], T_RIG)
    _, Ha = ss.freqs(b, a, worN=[PAPER.omega1])
    rel = abs(Hd[0] - Ha[0]) / abs(Ha[0])
    assert 1e-9 < cond[0] < 1e-8  # the honest limit at T = 0.25 ms
    assert rel <= 4 * cond[0]
    assert abs(Hd[0]) < 0.02  # a notch: -34 dB


@pytest.mark.parametrize("T", [T_RIG, 1e-3, 2e-2])
@pytest.mark.parametrize("prewarp", [True, False])
def test_compensator_coefficients_are_scipy_bilinear(T, prewarp):
    p = CompensatorParameters(246.1, 0.228, prewarp=prewarp)
    coef = compensator_coefficients(p, T)
    b, a = p.analog()
    fs = _K(p, T) / 2 if prewarp else 1.0 / T
    bz, az = ss.bilinear(b, a, fs=fs)
    bz, az = bz / az[0], az / az[0]
    assert coef.shape == (5,) and coef.dtype == np.float64
    np.testing.assert_allclose(coef[:3], bz, rtol=1e-13, atol=1e-15 * np.abs(bz).max())
    np.testing.assert_allclose(coef[3:], az[1:], rtol=1e-13, atol=1e-15)


def test_compensator_poles_are_stable_and_dc_gain_is_one():
    for T in (T_RIG, 1e-3, 1e-2):
        coef = compensator_coefficients(PAPER, T)
        assert _stable_quadratic(coef[3], coef[4])
        assert np.all(np.abs(np.roots([1.0, coef[3], coef[4]])) < 1.0)
        assert np.all(np.abs(np.roots(coef[:3])) < 1.0)  # minimum phase, like G_c
        dc = coef[:3].sum() / (1.0 + coef[3] + coef[4])
        assert dc == pytest.approx(1.0, rel=1e-9)


def test_paper_constants():
    assert PAPER.omega1_sq == 246.1
    assert PAPER.two_zeta1_omega1 == 0.228
    assert PAPER.omega_f_sq == 1000.0
    assert PAPER.two_zeta_f_omega_f == 33.0
    assert PAPER.prewarp is True
    b, a = PAPER.analog()
    np.testing.assert_allclose(b, [1 / 246.1, 0.228 / 246.1, 1.0], rtol=1e-15)
    np.testing.assert_allclose(a, [1 / 1000, 33 / 1000, 1.0], rtol=1e-15)
    assert PAPER.omega1 / (2 * math.pi) == pytest.approx(2.4968, abs=1e-4)  # Hz
    assert PAPER.zeta1 == pytest.approx(0.228 / (2 * math.sqrt(246.1)), rel=1e-15)


def test_from_mode_round_trip():
    p = CompensatorParameters.from_mode(2.5, 0.01, omega_f_sq=900.0, prewarp=False)
    assert p.omega1_sq == pytest.approx((2 * math.pi * 2.5) ** 2, rel=1e-15)
    assert p.two_zeta1_omega1 == pytest.approx(2 * 0.01 * 2 * math.pi * 2.5, rel=1e-15)
    assert p.zeta1 == pytest.approx(0.01, rel=1e-14)
    assert (p.omega_f_sq, p.two_zeta_f_omega_f, p.prewarp) == (900.0, 33.0, False)


def test_model_compensator_reproduces_the_papers_mode():
    from estimator_core.model.modes import modal_basis

    p = model_compensator(modal_basis(RigParameters(), "pinned", 1))
    assert p.omega1_sq == pytest.approx(246.1, rel=0.01)
    assert p.two_zeta1_omega1 == pytest.approx(0.228, rel=0.01)
    assert p.omega1_sq == pytest.approx(244.6, abs=0.1)  # known value of the reference rig
    assert p.two_zeta1_omega1 == pytest.approx(0.2283, abs=1e-4)
    assert (p.omega_f_sq, p.two_zeta_f_omega_f, p.prewarp) == (1000.0, 33.0, True)
    coef = compensator_coefficients(p, T_RIG)
    assert _stable_quadratic(coef[3], coef[4])


# ---------------------------------------------------------------------------------------------
# kernels


def _random_biquad(rng):
    r, th = rng.uniform(0.3, 0.95), rng.uniform(0.1, 3.0)
    return np.array([*rng.standard_normal(3), -2 * r * math.cos(th), r * r])


def _biquads(rng):
    return [compensator_coefficients(PAPER, T_RIG), compensator_coefficients(PAPER, 1e-2),
            _random_biquad(rng)]


def _first_orders(rng):
    return [highpass_coefficients(0.05, T_RIG), highpass_coefficients(3.0, 1e-2),
            np.array([*rng.standard_normal(2), rng.uniform(-0.95, 0.95)])]


def test_biquad_step_is_lfilter():
    rng = np.random.default_rng(1)
    x = rng.standard_normal(2000)
    for coef in _biquads(rng):
        b, a = coef[:3], np.r_[1.0, coef[3:]]
        y = _run(biquad_step, coef, np.zeros(2), x)
        y_ref = ss.lfilter(b, a, x)
        np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-12 * np.abs(y_ref).max())
        # a nonzero initial state means the same as scipy's zi (transposed direct form II)
        zi = rng.standard_normal(2)
        y = _run(biquad_step, coef, zi.copy(), x)
        y_ref, _ = ss.lfilter(b, a, x, zi=zi)
        np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-12 * np.abs(y_ref).max())


def test_first_order_step_is_lfilter():
    rng = np.random.default_rng(2)
    x = rng.standard_normal(2000) + 0.3
    for coef in _first_orders(rng):
        b, a = coef[:2], np.r_[1.0, coef[2]]
        y = _run(first_order_step, coef, np.zeros(1), x)
        y_ref = ss.lfilter(b, a, x)
        np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-12 * np.abs(y_ref).max())
        zi = rng.standard_normal(1)
        y = _run(first_order_step, coef, zi.copy(), x)
        y_ref, zf = ss.lfilter(b, a, x, zi=zi)
        np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-12 * np.abs(y_ref).max())


def test_state_is_updated_in_place_and_scalars_are_returned():
    coef = compensator_coefficients(PAPER, T_RIG)
    state = np.zeros(2)
    y = biquad_step(coef, state, 1.0)
    assert isinstance(y, float) and y == coef[0]
    np.testing.assert_array_equal(state, [coef[1] - coef[3] * y, coef[2] - coef[4] * y])
    s1 = np.zeros(1)
    h = highpass_coefficients(1.0, T_RIG)
    assert first_order_step(h, s1, 2.0) == 2.0 * h[0]
    assert s1[0] == 2.0 * h[1] - h[2] * 2.0 * h[0]
    assert biquad_reset_to_dc(coef, state, 1.0) is None
    assert first_order_reset_to_dc(h, s1, 1.0) is None


NEEDS_JIT = pytest.mark.skipif(os.environ.get("NUMBA_DISABLE_JIT") == "1",
                               reason="compares with the compiled code")


@NEEDS_JIT
def test_uncompiled_kernels_give_the_compiled_numbers():
    rng = np.random.default_rng(3)
    x = rng.standard_normal(2000)
    for coef in _biquads(rng):
        y_c = _run(biquad_step, coef, np.zeros(2), x)
        y_p = _run(biquad_step.py_func, coef, np.zeros(2), x)
        np.testing.assert_allclose(y_c, y_p, rtol=1e-14, atol=1e-14 * np.abs(y_p).max())
        s_c, s_p = np.zeros(2), np.zeros(2)
        biquad_reset_to_dc(coef, s_c, 0.7)
        biquad_reset_to_dc.py_func(coef, s_p, 0.7)
        np.testing.assert_allclose(s_c, s_p, rtol=1e-14)
    for coef in _first_orders(rng):
        y_c = _run(first_order_step, coef, np.zeros(1), x)
        y_p = _run(first_order_step.py_func, coef, np.zeros(1), x)
        np.testing.assert_allclose(y_c, y_p, rtol=1e-14, atol=1e-14 * np.abs(y_p).max())
        s_c, s_p = np.zeros(1), np.zeros(1)
        first_order_reset_to_dc(coef, s_c, 0.7)
        first_order_reset_to_dc.py_func(coef, s_p, 0.7)
        np.testing.assert_allclose(s_c, s_p, rtol=1e-14)


@njit_borrowing(cache=False)
def _borrowed_chain(c2, s2, c1, s1, x, y):
    """A reference-count-free entry point: numba refuses to compile it if a kernel allocates."""
    biquad_reset_to_dc(c2, s2, x[0])
    first_order_reset_to_dc(c1, s1, 0.0)
    for i in range(x.size):
        y[i] = first_order_step(c1, s1, biquad_step(c2, s2, x[i]))


@NEEDS_JIT
def test_kernels_run_below_a_reference_count_free_entry_point():
    rng = np.random.default_rng(4)
    x = rng.standard_normal(500)
    c2, c1 = compensator_coefficients(PAPER, T_RIG), highpass_coefficients(0.5, T_RIG)
    y = np.empty_like(x)
    _borrowed_chain(c2, np.zeros(2), c1, np.zeros(1), x, y)
    zi = ss.lfilter_zi(c2[:3], np.r_[1.0, c2[3:]]) * x[0]
    u = ss.lfilter(c2[:3], np.r_[1.0, c2[3:]], x, zi=zi)[0]
    y_ref = ss.lfilter(c1[:2], np.r_[1.0, c1[2]], u)
    np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-12 * np.abs(y_ref).max())


# ---------------------------------------------------------------------------------------------
# reset to DC


def test_biquad_reset_to_dc_starts_without_transient():
    rng = np.random.default_rng(5)
    for coef in _biquads(rng):
        g = coef[:3].sum() / (1.0 + coef[3] + coef[4])
        for x in (1.0, -3.7, 0.0):
            state = rng.standard_normal(2)
            biquad_reset_to_dc(coef, state, x)
            np.testing.assert_allclose(state, ss.lfilter_zi(coef[:3], np.r_[1.0, coef[3:]]) * x,
                                       rtol=1e-9, atol=1e-12)
            y = _run(biquad_step, coef, state, np.full(300, x))
            np.testing.assert_allclose(y, g * x, rtol=1e-12, atol=1e-12)
    # the compensator passes a constant unchanged (DC gain 1)
    state = np.zeros(2)
    coef = compensator_coefficients(PAPER, T_RIG)
    biquad_reset_to_dc(coef, state, 0.25)
    assert biquad_step(coef, state, 0.25) == pytest.approx(0.25, rel=1e-9)


def test_first_order_reset_to_dc_starts_without_transient():
    rng = np.random.default_rng(6)
    for coef in _first_orders(rng):
        g = (coef[0] + coef[1]) / (1.0 + coef[2])
        for x in (1.0, -3.7):
            state = rng.standard_normal(1)
            first_order_reset_to_dc(coef, state, x)
            y = _run(first_order_step, coef, state, np.full(300, x))
            np.testing.assert_allclose(y, g * x, rtol=1e-12, atol=1e-12)
    # a reset high-pass outputs exactly 0 for its constant input
    h = highpass_coefficients(0.05, T_RIG)
    state = np.zeros(1)
    first_order_reset_to_dc(h, state, 5.0)
    assert _run(first_order_step, h, state, np.full(10, 5.0)).tolist() == [0.0] * 10
    # without the reset there is a transient
    assert first_order_step(h, np.zeros(1), 5.0) == pytest.approx(5.0 * h[0])


# ---------------------------------------------------------------------------------------------
# high-pass


@pytest.mark.parametrize("corner_hz, T", [(0.05, T_RIG), (1.0, T_RIG), (3.0, 1e-2),
                                          (40.0, 1e-2)])
def test_highpass_gains_and_corner(corner_hz, T):
    h = highpass_coefficients(corner_hz, T)
    assert h.shape == (3,) and h.dtype == np.float64
    assert h[0] + h[1] == 0.0  # DC gain exactly 0
    assert (h[0] - h[1]) / (1.0 - h[2]) == pytest.approx(1.0, rel=1e-14)  # gain 1 at Nyquist
    wc = 2 * math.pi * corner_hz
    H, _ = _response(h, [wc], T)
    assert abs(H[0]) == pytest.approx(1 / math.sqrt(2), rel=1e-12)  # -3 dB at the corner
    assert abs(h[2]) < 1.0
    K = wc / math.tan(wc * T / 2)
    bz, az = ss.bilinear([1.0, 0.0], [1.0, wc], fs=K / 2)
    np.testing.assert_allclose(h, np.r_[bz / az[0], az[1] / az[0]], rtol=1e-13, atol=1e-16)
    # monotone magnitude between DC and Nyquist (to rounding where it saturates at 1)
    w = np.linspace(1e-3, 0.999 * math.pi / T, 500)
    assert np.all(np.diff(np.abs(_response(h, w, T)[0])) >= -4 * EPS)


def test_highpass_parameters_defaults_and_bypass():
    hp = HighPassParameters()
    assert (hp.gauge_hz, hp.velocity_error_hz, hp.acceleration_hz) == (0.0, 0.05, 0.05)
    c = hp.coefficients(T_RIG)
    assert len(c) == 3
    np.testing.assert_array_equal(c.gauge, [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(c.velocity_error, highpass_coefficients(0.05, T_RIG))
    np.testing.assert_array_equal(c[2], highpass_coefficients(0.05, T_RIG))
    x = np.random.default_rng(7).standard_normal(100)
    np.testing.assert_array_equal(_run(first_order_step, c.gauge, np.zeros(1), x), x)
    state = np.zeros(1)
    first_order_reset_to_dc(c.gauge, state, 3.0)
    assert state[0] == 0.0
    c = HighPassParameters(gauge_hz=0.01, velocity_error_hz=0.0, acceleration_hz=2.0)
    c = c.coefficients(T_RIG)
    np.testing.assert_array_equal(c.velocity_error, [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(c.acceleration, highpass_coefficients(2.0, T_RIG))


def test_tustin_first_order_is_scipy_bilinear():
    for b, a, T, wp in [([2.0, 3.0], [0.5, 4.0], 1e-3, None), ([1.0], [0.1, 1.0], 1e-2, 5.0),
                        ([1.0, 0.0], [1.0, 0.3], T_RIG, 0.3)]:
        K = 2 / T if wp is None else wp / math.tan(wp * T / 2)
        bz, az = ss.bilinear(b, a, fs=K / 2)
        c = tustin_first_order(b, a, T, prewarp_rad_s=wp)
        np.testing.assert_allclose(c, np.r_[bz / az[0], az[1:] / az[0]], rtol=1e-13,
                                   atol=1e-15)


def test_tustin_biquad_is_scipy_bilinear_for_general_sections():
    rng = np.random.default_rng(8)
    for _ in range(20):
        b = rng.standard_normal(3)
        a = np.r_[rng.uniform(0.1, 2.0), rng.uniform(0.0, 5.0), rng.uniform(0.1, 50.0)]
        T = rng.uniform(1e-4, 1e-1)
        wp = rng.uniform(0.01, 0.99) * math.pi / T if rng.random() < 0.5 else None
        K = 2 / T if wp is None else wp / math.tan(wp * T / 2)
        bz, az = ss.bilinear(b, a, fs=K / 2)
        bz, az = bz / az[0], az / az[0]
        c = tustin_biquad(b, a, T, prewarp_rad_s=wp)
        scale = np.abs(bz).max()
        np.testing.assert_allclose(c[:3], bz, rtol=1e-12, atol=1e-14 * scale)
        np.testing.assert_allclose(c[3:], az[1:], rtol=1e-12, atol=1e-14)
        if wp is not None:  # exact at the pre-warp frequency
            H, cond = _response(c, [wp], T)
            assert abs(H[0] - np.polyval(b, 1j * wp) / np.polyval(a, 1j * wp)) <= (
                20 * cond[0] * abs(H[0]) + 1e-13)
    # a lower-degree numerator is left-padded, as in scipy
    np.testing.assert_array_equal(tustin_biquad([1.0], [1.0, 2.0, 3.0], 0.01),
                                  tustin_biquad([0.0, 0.0, 1.0], [1.0, 2.0, 3.0], 0.01))


# ---------------------------------------------------------------------------------------------
# validation


@pytest.mark.parametrize("kwargs, field", [
    (dict(omega1_sq=-246.1), "omega1_sq"),
    (dict(omega1_sq=float("nan")), "omega1_sq"),
    (dict(two_zeta1_omega1=0.0), "two_zeta1_omega1"),
    (dict(two_zeta1_omega1=float("inf")), "two_zeta1_omega1"),
    (dict(omega_f_sq=0.0), "omega_f_sq"),
    (dict(two_zeta_f_omega_f=-33.0), "two_zeta_f_omega_f"),  # unstable filter poles
    (dict(omega1_sq=True), "omega1_sq"),
    (dict(prewarp="yes"), "prewarp"),
])
def test_compensator_parameters_validation(kwargs, field):
    args = dict(omega1_sq=246.1, two_zeta1_omega1=0.228) | kwargs
    with pytest.raises(ParameterError, match=f"CompensatorParameters.{field}"):
        CompensatorParameters(**args)


def test_compensator_validation_against_the_sample_time():
    with pytest.raises(ParameterError, match="omega1_sq.*Nyquist"):
        compensator_coefficients(PAPER, 0.25)  # pi/T = 12.6 rad/s < w1 = 15.7 rad/s
    with pytest.raises(ParameterError, match="omega1_sq.*Nyquist"):
        compensator_coefficients(CompensatorParameters(246.1, 0.228, prewarp=False), 0.25)
    compensator_coefficients(PAPER, 0.19)  # just below: fine
    for T in (0.0, -1e-3, float("nan")):
        with pytest.raises(ParameterError, match="sample time T"):
            compensator_coefficients(PAPER, T)
    with pytest.raises(ParameterError, match="frequency_hz"):
        CompensatorParameters.from_mode(-2.5, 0.01)
    with pytest.raises(ParameterError, match="damping_ratio"):
        CompensatorParameters.from_mode(2.5, float("nan"))


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), 2.5, 10.5, "0.1", None])
@pytest.mark.parametrize("field", ["gauge_hz", "velocity_error_hz", "acceleration_hz"])
def test_highpass_parameters_validation(field, bad):
    with pytest.raises(ParameterError, match=f"HighPassParameters.{field}"):
        HighPassParameters(**{field: bad})


def test_highpass_validation_against_the_sample_time():
    hp = HighPassParameters(velocity_error_hz=0.05, acceleration_hz=1.5)
    with pytest.raises(ParameterError, match="acceleration_hz.*Nyquist"):
        hp.coefficients(0.4)  # 0.5/T = 1.25 Hz
    hp.coefficients(0.2)  # 0.5/T = 2.5 Hz: fine
    with pytest.raises(ParameterError, match="sample time T"):
        hp.coefficients(-1.0)
    for corner in (0.0, -1.0, float("nan"), 2000.0, 3000.0):
        with pytest.raises(ParameterError, match="corner_hz"):
            highpass_coefficients(corner, T_RIG)  # Nyquist 2000 Hz
    highpass_coefficients(1999.0, T_RIG)


@pytest.mark.parametrize("wp", [0.0, -1.0, math.pi / 1e-3, 5000.0, float("nan")])
def test_prewarp_outside_the_nyquist_band_is_refused(wp):
    with pytest.raises(ParameterError, match="prewarp_rad_s"):
        tustin_biquad([1.0, 0.0, 1.0], [1.0, 1.0, 1.0], 1e-3, prewarp_rad_s=wp)
    with pytest.raises(ParameterError, match="prewarp_rad_s"):
        tustin_first_order([1.0, 0.0], [1.0, 1.0], 1e-3, prewarp_rad_s=wp)


def test_tustin_input_validation():
    with pytest.raises(ParameterError, match="b_s"):
        tustin_biquad([1.0, float("nan"), 1.0], [1.0, 1.0, 1.0], 1e-3)
    with pytest.raises(ParameterError, match="b_s"):
        tustin_biquad([1.0, 0.0, 0.0, 1.0], [1.0, 1.0, 1.0], 1e-3)
    with pytest.raises(ParameterError, match="a_s"):
        tustin_biquad([1.0], [0.0, 1.0, 1.0], 1e-3)  # not second order
    with pytest.raises(ParameterError, match="a_s"):
        tustin_first_order([1.0], [0.0, 1.0], 1e-3)
    with pytest.raises(ParameterError, match="a_s"):
        tustin_first_order([1.0], ["x", 1.0], 1e-3)
    with pytest.raises(ParameterError, match="a_s has a root"):
        tustin_first_order([1.0], [1.0, -2000.0], 1e-3)  # pole at s = 2/T
    with pytest.raises(ParameterError, match="sample time T"):
        tustin_first_order([1.0], [1.0, 1.0], float("inf"))


# ---------------------------------------------------------------------------------------------
# properties

fraction = st.floats(1e-3, 0.9)
sample_time = st.floats(1e-4, 1e-1)


@settings(max_examples=200, deadline=None)
@given(T=sample_time, f1=fraction, z1=st.floats(1e-4, 3.0), ff=st.floats(1e-3, 5.0),
       zf=st.floats(1e-3, 3.0), prewarp=st.booleans())
def test_property_compensator_is_stable_with_unit_dc_gain(T, f1, z1, ff, zf, prewarp):
    nyquist_hz = 0.5 / T
    wf = 2 * math.pi * ff * nyquist_hz
    p = CompensatorParameters.from_mode(f1 * nyquist_hz, z1, omega_f_sq=wf * wf,
                                        two_zeta_f_omega_f=2 * zf * wf, prewarp=prewarp)
    c = compensator_coefficients(p, T)
    assert np.all(np.isfinite(c))
    assert _stable_quadratic(c[3], c[4])
    assert np.all(np.abs(np.roots([1.0, c[3], c[4]])) < 1.0)
    b_sum, a_sum = c[:3].sum(), 1.0 + c[3] + c[4]
    tol = 50 * EPS * (np.abs(c[:3]).sum() / abs(b_sum) + (1 + np.abs(c[3:]).sum()) / abs(a_sum))
    assert b_sum / a_sum == pytest.approx(1.0, rel=tol)


@settings(max_examples=200, deadline=None)
@given(T=sample_time, fc=st.floats(1e-4, 0.99))
def test_property_highpass_is_stable_with_zero_dc_gain(T, fc):
    h = highpass_coefficients(fc * 0.5 / T, T)
    assert abs(h[2]) < 1.0
    assert h[0] + h[1] == 0.0
    assert (h[0] - h[1]) / (1.0 - h[2]) == pytest.approx(1.0, rel=1e-12)
    state = np.zeros(1)
    first_order_reset_to_dc(h, state, 1.5)
    assert first_order_step(h, state, 1.5) == 0.0


@settings(max_examples=200, deadline=None)
@given(T=sample_time, a=st.tuples(st.floats(1e-3, 1e3), st.floats(1e-3, 1e3),
                                  st.floats(1e-3, 1e3)),
       b=st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(0.1, 1e3)),
       wp=st.one_of(st.none(), fraction))
def test_property_tustin_keeps_stable_sections_stable_and_dc_gain(T, a, b, wp):
    """a Hurwitz denominator (all coefficients > 0) maps to poles inside the unit circle, and
    the bilinear transform maps s = 0 to z = 1 (DC gain b0 / a0 with or without pre-warp)."""
    c = tustin_biquad(b, a, T, prewarp_rad_s=None if wp is None else wp * math.pi / T)
    assert _stable_quadratic(c[3], c[4])
    a_sum = 1.0 + c[3] + c[4]
    tol = 50 * EPS * ((1 + np.abs(c[3:]).sum()) / abs(a_sum)
                      + np.abs(c[:3]).sum() / max(abs(c[:3].sum()), 1e-300))
    assert c[:3].sum() / a_sum == pytest.approx(b[2] / a[2], rel=tol, abs=1e-300)
