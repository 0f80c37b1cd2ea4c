"""The modal basis is computed once per configuration: memoised in the process, cached on disk
(estimator_core/_setup_cache.py), shared read-only, and equal to a fresh computation."""

from __future__ import annotations

import numpy as np
import pytest

from estimator_core import _setup_cache
from estimator_core.model import modes
from estimator_core.model.modes import compute_modal_basis, modal_basis
from estimator_core.params import RigParameters

RIG = RigParameters()
SMALL = RigParameters(n_elements=20)  # a 20-element beam: the cache mechanics, computed fast


def _arrays(basis) -> dict[str, object]:
    out = {"Phi": basis.Phi, "family_omegas": basis.family_omegas,
           "omega_1_locked": basis.omega_1_locked, "beta": basis.beta}
    out.update({f"constants.{k}": v for k, v in basis.constants._asdict().items()})
    return out


def _assert_same(a, b) -> None:
    """Bit for bit (the disk cache is keyed by everything the numbers depend on)."""
    assert (a.rig, a.family, a.n_modes) == (b.rig, b.family, b.n_modes)
    x, y = _arrays(a), _arrays(b)
    assert x.keys() == y.keys()
    for key in x:
        assert type(x[key]) is type(y[key]), key
        np.testing.assert_array_equal(x[key], y[key], err_msg=key, strict=True)


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    """An empty disk cache and an empty in-process memo."""
    monkeypatch.setenv(_setup_cache.ENV_VAR, str(tmp_path))
    monkeypatch.setattr(modes, "_MEMO", type(modes._MEMO)())
    return tmp_path


@pytest.mark.parametrize("rig,family,n", [(RIG, "pinned", 6), (SMALL, "clamped", 4)],
                         ids=["reference-pinned-6", "small-clamped-4"])
def test_memoised_basis_equals_a_fresh_computation_and_is_read_only(rig, family, n):
    basis = modal_basis(rig, family, n)
    assert modal_basis(rig, family, n) is basis  # computed once
    same = RigParameters(n_elements=rig.n_elements)  # keyed by the parameters' values
    assert same is not rig and modal_basis(same, family, n) is basis
    fresh = compute_modal_basis(rig, family, n)
    _assert_same(basis, fresh)
    assert fresh.Phi.flags.writeable and fresh.constants.M_ee.flags.writeable  # a private copy
    for key, value in _arrays(basis).items():
        if isinstance(value, np.ndarray):
            assert not value.flags.writeable, key
            with pytest.raises(ValueError, match="read-only"):
                value[(0,) * value.ndim] = 1.0
    for name in ("K", "M", "M_beam", "M_translational"):
        assert not getattr(basis.beam, name).flags.writeable, name


def test_other_parameters_are_another_configuration():
    other = SMALL.with_mismatch(ei_scale=1.03)
    a, b = modal_basis(SMALL, "pinned", 2), modal_basis(other, "pinned", 2)
    assert a is not b
    # (eigh's subset solver resolves the lowest eigenvalues to ~1e-5 of their value)
    assert b.family_omegas[0] == pytest.approx(a.family_omegas[0] * np.sqrt(1.03), rel=1e-4)
    _assert_same(b, compute_modal_basis(other, "pinned", 2))


def test_disk_cache_round_trip_is_exact(fresh_cache):
    first = modal_basis(SMALL, "clamped", 3)
    files = list(fresh_cache.glob("*/*.npz"))
    assert len(files) == 1
    modes._MEMO.clear()  # as a new process would start
    loaded = modal_basis(SMALL, "clamped", 3)
    assert loaded is not first
    _assert_same(loaded, first)
    _assert_same(loaded, compute_modal_basis(SMALL, "clamped", 3))
    assert not loaded.Phi.flags.writeable and not loaded.constants.C_kappa.flags.writeable


def test_a_damaged_cache_file_is_recomputed(fresh_cache):
    modal_basis(SMALL, "pinned", 2)
    (path,) = fresh_cache.glob("*/*.npz")
    path.write_bytes(b"not an npz file")
    modes._MEMO.clear()
    _assert_same(modal_basis(SMALL, "pinned", 2), compute_modal_basis(SMALL, "pinned", 2))
    assert path.stat().st_size > 1000  # rewritten


def test_an_unwritable_cache_location_is_not_an_error(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache directory would be")
    monkeypatch.setenv(_setup_cache.ENV_VAR, str(blocker / "cache"))
    monkeypatch.setattr(modes, "_MEMO", type(modes._MEMO)())
    _assert_same(modal_basis(SMALL, "pinned", 1), compute_modal_basis(SMALL, "pinned", 1))
    assert not (blocker / "cache").exists()
