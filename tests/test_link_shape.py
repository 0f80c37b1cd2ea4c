"""The drawing kernel estimator_core.model.link_shape against the model (ee_position) and the
emulator's closed configurations."""

from __future__ import annotations

import numpy as np
import pytest

from estimator_core.model.dynamics import constraints, ee_position
from estimator_core.model.link_shape import (
    joint_point,
    link_sampling,
    long_link_points,
    short_link_points,
    sled_points,
)
from estimator_core.model.modes import modal_basis
from estimator_core.params import HOME_POSE, RigParameters

RIG = RigParameters()


@pytest.fixture(scope="module", params=[("pinned", 3), ("clamped", 4)],
                ids=lambda p: f"{p[0]}-{p[1]}")
def basis(request):
    family, n = request.param
    return modal_basis(RIG, family, n)


def random_pose(rng, n_modes):
    q = np.concatenate([[rng.uniform(0.6, 2.4), rng.uniform(0.6, 2.4)],
                        rng.normal(0.0, 0.02, n_modes)])
    s = rng.uniform(-RIG.stroke, RIG.stroke, 2)
    return q, s


def test_tip_equals_model_ee_position(basis):
    rng = np.random.default_rng(1)
    smp = link_sampling(basis, 41)
    assert smp.positions[-1] == RIG.L and smp.positions[0] == 0.0
    for _ in range(50):
        q, s = random_pose(rng, basis.n_modes)
        tip = long_link_points(smp, q, s)[-1]
        np.testing.assert_allclose(tip, ee_position(q, s, basis.constants), rtol=0, atol=1e-12)


def test_deflection_follows_mode_shapes_and_exaggeration(basis):
    rng = np.random.default_rng(2)
    smp = link_sampling(basis, 33)
    q, s = random_pose(rng, basis.n_modes)
    q_rigid = q.copy()
    q_rigid[2:] = 0.0
    p1 = long_link_points(smp, q, s)
    p0 = long_link_points(smp, q_rigid, s)
    p10 = long_link_points(smp, q, s, exaggeration=10.0)
    e2 = np.array([-np.sin(q[0]), np.cos(q[0])])
    w = basis.shape(smp.positions, 0) @ q[2:]
    np.testing.assert_allclose((p1 - p0) @ e2, w, atol=1e-13)
    np.testing.assert_allclose(p10 - p0, 10.0 * (p1 - p0), atol=1e-12)
    assert np.max(np.abs(w)) > 1e-4  # the pose really is deformed


def test_zero_deflection_is_a_straight_line_of_length_L(basis):
    smp = link_sampling(basis, 51)
    q = np.zeros(2 + basis.n_modes)
    q[0], q[1] = 1.1, 2.0
    s = np.array([0.05, -0.1])
    for g in (1.0, 25.0):
        p = long_link_points(smp, q, s, exaggeration=g)
        np.testing.assert_allclose(p[0], [RIG.x_10 + s[0], 0.0], atol=1e-15)
        d = p - p[0]
        np.testing.assert_allclose(d[:, 0] * np.sin(q[0]) - d[:, 1] * np.cos(q[0]), 0.0,
                                   atol=1e-15)  # on the line through P_1 along e_1
        seg = np.hypot(*np.diff(p, axis=0).T)
        assert seg.sum() == pytest.approx(RIG.L, abs=1e-12)
        assert np.linalg.norm(p[-1] - p[0]) == pytest.approx(RIG.L, abs=1e-12)


def test_sampling_contains_the_joint():
    b = modal_basis(RIG, "clamped", 2)
    for n in (2, 11, 100, 101):  # 0.6 is a grid point for 11 and 101, not for 100 or 2
        smp = link_sampling(b, n)
        assert smp.positions[smp.joint_index] == RIG.l_J
        assert np.all(np.diff(smp.positions) > 0)
        assert smp.n_points in (n, n + 1)


def closed_state(family, n_modes, rng, deform):
    from rig_emulator.plant.emulator import EmulatorConfig, RigEmulator

    emu = RigEmulator(EmulatorConfig(n_modes=n_modes, family=family), rng, ee_start=HOME_POSE)
    tr = emu.truth()
    if deform:
        q = tr.q.copy()
        q[2:] = rng.normal(0.0, 0.01, n_modes)
        emu.reset_state(q, np.zeros_like(q), tr.s, np.zeros(2))
        tr = emu.truth()
    return emu.basis, tr


@pytest.mark.parametrize("family", ["pinned", "clamped"])
@pytest.mark.parametrize("deform", [False, True], ids=["start-pose", "deformed"])
def test_joint_meets_short_link_in_closed_configuration(family, deform):
    basis, tr = closed_state(family, 3, np.random.default_rng(3), deform)
    assert np.max(np.abs(constraints(tr.q, tr.s, basis.constants))) < 1e-9
    smp = link_sampling(basis, 64)
    pts = long_link_points(smp, tr.q, tr.s)
    short = short_link_points(smp, tr.q, tr.s)
    np.testing.assert_allclose(pts[smp.joint_index], short[1], atol=1e-9)
    np.testing.assert_allclose(joint_point(smp, tr.q, tr.s), short[1], atol=1e-9)
    np.testing.assert_allclose(short[0], sled_points(smp, tr.s)[1], atol=0)
    np.testing.assert_allclose(sled_points(smp, tr.s)[0], pts[0], atol=0)
    if not deform:  # the start pose is the home pose, undeformed
        np.testing.assert_allclose(pts[-1], HOME_POSE, atol=1e-9)
    else:
        assert np.max(np.abs(tr.q[2:])) > 1e-3


def test_bad_input_is_rejected_with_a_clear_message():
    b = modal_basis(RIG, "pinned", 2)
    smp = link_sampling(b, 11)
    with pytest.raises(ValueError, match=r"2 \+ n_modes = 4"):
        long_link_points(smp, np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="s must be"):
        long_link_points(smp, np.zeros(4), np.zeros(3))
    with pytest.raises(ValueError, match="exaggeration"):
        long_link_points(smp, np.zeros(4), np.zeros(2), exaggeration=-1.0)
    with pytest.raises(ValueError, match="out must be"):
        long_link_points(smp, np.zeros(4), np.zeros(2), out=np.empty((3, 2)))
    with pytest.raises(ValueError, match="n_points"):
        link_sampling(b, 1)


def test_out_array_is_filled_in_place():
    b = modal_basis(RIG, "pinned", 2)
    smp = link_sampling(b, 11)
    out = np.full((smp.n_points, 2), np.nan)
    q = np.array([1.0, 2.0, 0.01, -0.002])
    r = long_link_points(smp, q, np.zeros(2), out=out)
    assert r is out
    np.testing.assert_array_equal(out, long_link_points(smp, q, np.zeros(2)))
