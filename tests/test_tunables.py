"""One source for each tunable (issue 11): estimator_core.tunables holds the names, units and
bounds of the gains and the estimator tuning and the one check; the parameter dataclasses, the
HTTP models, the loop's commands, the config reply and the dashboard derive from it."""

from __future__ import annotations

import dataclasses
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from estimator_core import tunables
from estimator_core.params import ParameterError
from estimator_core.tunables import (
    CONTROLLER_TUNABLES,
    ESTIMATOR_NAMES,
    GAIN_NAMES,
    TUNABLES,
    Interval,
    check,
)

ROOT = Path(__file__).resolve().parent.parent


def test_imports_neither_numba_nor_numpy():
    code = ("import sys, estimator_core.tunables; "
            "assert 'numba' not in sys.modules and 'numpy' not in sys.modules, "
            "sorted(m for m in sys.modules if m.split('.')[0] in ('numba', 'numpy'))")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=60)


def test_every_tunable_is_described():
    for name, t in TUNABLES.items():
        assert t.name == name and t.symbol and t.unit and t.description and t.block
        assert "\n" not in t.description
        assert t.bounds.lower < t.bounds.upper
        assert (t.unstable_bounds is not None) == (name in tunables.BOX_GAINS)
    assert GAIN_NAMES == ("P", "D", "K", "velocity_error_hz", "acceleration_hz", "gauge_hz",
                          "return_frequency_hz")
    assert ESTIMATOR_NAMES == ("sigma_m", "q_position", "q_velocity", "q_offset", "sigma_kappa")


def test_interval_ends_and_text():
    closed, wide = Interval(5.0, 20.0), Interval(0.0, 200.0, lower_open=True)
    assert 5.0 in closed and 20.0 in closed and 4.99 not in closed and math.nan not in closed
    assert 0.0 not in wide and 1e-9 in wide and 200.0 in wide and 200.1 not in wide
    assert closed.text("1/s") == "[5, 20] 1/s"
    assert wide.text("1/s") == "[0, 200] 1/s, 0 excluded"


@pytest.mark.parametrize("name", list(TUNABLES))
def test_check_accepts_the_bounds_and_numpy_numbers_and_refuses_the_rest(name):
    t = TUNABLES[name]
    lo, hi = t.bounds.lower, t.bounds.upper
    for v in (lo, hi, 0.5 * (lo + hi), np.float64(hi), np.float32(0.5 * (lo + hi))):
        got = check(name, v)
        assert type(got) is float and got == float(v)
    outside = [lo - 1e-3 * max(1.0, abs(lo)), hi + 1e-3 * max(1.0, abs(hi))]
    for v in (*outside, math.nan, math.inf, -math.inf, "1", None, True, [lo]):
        with pytest.raises(ParameterError) as err:
            check(name, v, where="Block.")
        message = str(err.value)
        assert message.startswith(f"Block.{name} must be a number in {t.bounds.text(t.unit)}")
        assert message.endswith(f"got {v!r}") or "allow_unstable" in message


def test_P_and_D_outside_the_box_need_allow_unstable():
    with pytest.raises(ParameterError, match="allow_unstable") as err:
        check("D", 20.0)
    assert "[5, 12.5]" in str(err.value) and "docs/controller.md" in str(err.value)
    assert check("D", 20.0, allow_unstable=True) == 20.0
    for v in (0.0, 200.5):
        with pytest.raises(ParameterError, match=r"\[0, 200\] 1/s, 0 excluded") as err:
            check("D", v, allow_unstable=True)
        assert "pass allow_unstable" not in str(err.value)
    with pytest.raises(ParameterError) as err:
        check("D", 1e4)  # beyond the wider range too: allow_unstable would not help
    assert "pass allow_unstable" not in str(err.value)
    assert check("K", 10.0, allow_unstable=True) == 10.0  # no wider range for the others
    with pytest.raises(ParameterError):
        check("K", 11.0, allow_unstable=True)


# ----------------------------------------------------------------------------- derived


def _fields(cls) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


def test_loop_commands_and_replies_carry_the_tables_names():
    from server import protocol

    assert protocol.GAIN_NAMES == GAIN_NAMES
    assert protocol.ESTIMATOR_SETTINGS == ESTIMATOR_NAMES
    assert _fields(protocol.SetGains) == (*GAIN_NAMES, "allow_unstable")
    assert _fields(protocol.SetEstimator) == ESTIMATOR_NAMES
    assert _fields(protocol.EstimatorTuning) == ESTIMATOR_NAMES
    assert _fields(protocol.Gains)[:len(GAIN_NAMES)] == GAIN_NAMES
    assert protocol.CONTROLLER_MODES is tunables.CONTROLLER_MODES


def test_api_models_carry_the_tables_names_bounds_and_units():
    from server import api_models as m

    assert tuple(m.GainsUpdate.model_fields) == ("allow_unstable", *GAIN_NAMES)
    assert tuple(m.EstimatorUpdate.model_fields) == ESTIMATOR_NAMES
    assert tuple(m.GainsReply.model_fields)[:len(GAIN_NAMES)] == GAIN_NAMES
    schema = {**m.GainsUpdate.model_json_schema()["properties"],
              **m.EstimatorUpdate.model_json_schema()["properties"]}
    for name, t in TUNABLES.items():
        text = schema[name]["description"]
        assert t.description in text and t.bounds.text(t.unit) in text
        wide = t.allowed(allow_unstable=True)
        assert schema[name].get("exclusiveMinimum" if wide.lower_open else "minimum") \
            == wide.lower
        assert schema[name]["maximum"] == wide.upper


@pytest.mark.parametrize("name, value", [("K", 11.0), ("gauge_hz", 3.0), ("D", 20.0),
                                         ("sigma_m", -1.0), ("q_offset", 2.0)])
def test_the_api_the_loop_and_the_dataclasses_give_the_one_message(name, value):
    """One check, one message: the API's field error is check()'s message; the dataclasses
    prefix it with their name."""
    from pydantic import ValidationError

    from estimator_core.control.controller import ControllerParameters
    from estimator_core.control.filters import HighPassParameters
    from estimator_core.estimation.actuator_filter import ActuatorFilterParameters
    from estimator_core.estimation.dae_ukf import DaeUkfParameters
    from server.api_models import EstimatorUpdate, GainsUpdate

    with pytest.raises(ParameterError) as err:
        check(name, value)
    message = str(err.value)
    model = GainsUpdate if name in GAIN_NAMES else EstimatorUpdate
    with pytest.raises(ValidationError) as api:
        model(**{name: value})
    (error,) = api.value.errors()
    assert error["type"] == "value_error" and error["msg"] == f"Value error, {message}"
    block = {"ControllerParameters": (ControllerParameters, "controller "),
             "HighPassParameters": (HighPassParameters, "HighPassParameters."),
             "ActuatorFilterParameters": (ActuatorFilterParameters,
                                          "ActuatorFilterParameters."),
             "DaeUkfParameters": (DaeUkfParameters, "DaeUkfParameters.")}
    cls, prefix = block[TUNABLES[name].block]
    assert name in _fields(cls)
    with pytest.raises(ParameterError) as err:
        cls(**{name: value})
    assert str(err.value) == prefix + message


def test_dataclass_defaults_lie_in_the_tables_ranges():
    from estimator_core.control.controller import ControllerParameters
    from estimator_core.control.filters import HighPassParameters
    from estimator_core.estimation.actuator_filter import ActuatorFilterParameters
    from estimator_core.estimation.dae_ukf import DaeUkfParameters

    dae = DaeUkfParameters()
    values = {**{n: getattr(ControllerParameters(), n, None) for n in GAIN_NAMES},
              **dataclasses.asdict(HighPassParameters()),
              "sigma_m": ActuatorFilterParameters().sigma_m, "q_position": dae.q_position,
              "q_velocity": dae.used_q_velocity, "q_offset": dae.q_offset,
              "sigma_kappa": dae.sigma_kappa}
    for name in TUNABLES:
        assert check(name, values[name]) == values[name]
    for mode in tunables.CONTROLLER_MODES:
        p = ControllerParameters.for_mode(mode)
        assert p.within_box and p.warning is None


def test_the_controllers_aliases_are_the_tables_values():
    from estimator_core.control import controller

    for alias, name in (("P_BOUNDS", "P"), ("D_BOUNDS", "D"), ("K_BOUNDS", "K"),
                        ("RETURN_BOUNDS_HZ", "return_frequency_hz")):
        assert getattr(controller, alias) == tunables.box(name)
    for flag in ("FLAG_SATURATED", "FLAG_SINGULAR", "FLAG_NONFINITE"):
        assert getattr(controller, flag) is getattr(tunables, flag)
    assert "docs/controller.md" in controller.ControllerParameters(
        D=20.0, allow_unstable=True).warning


def test_flags_are_distinct_bits_defined_once():
    from rig_emulator.loop import closedloop
    from server.loop import core

    flags = {n: getattr(tunables, n) for n in dir(tunables) if n.startswith("FLAG_")}
    assert sorted(flags.values()) == [1, 2, 4, 8, 16]
    assert core.FLAG_FAULT is tunables.FLAG_FAULT
    assert closedloop.FLAG_FAULT == tunables.FLAG_FAULT  # closedloop should import it too
    assert closedloop.FLAG_ESTIMATOR_FAULT == tunables.FLAG_ESTIMATOR_FAULT


def test_config_reply_limits_are_the_tables():
    from server.api_models import gain_bounds

    bounds = gain_bounds()
    assert set(bounds) == {*GAIN_NAMES, "allow_unstable_max"}
    for name, t in CONTROLLER_TUNABLES.items():
        assert bounds[name]["range"] == [t.bounds.lower, t.bounds.upper]
        assert bounds[name]["unit"] == t.unit
    assert bounds["allow_unstable_max"] == TUNABLES["P"].unstable_bounds.upper


def test_the_dashboard_takes_its_limits_from_the_config_reply():
    """web/js/controls.js names every gain of the table and holds no bound of its own."""
    js = (ROOT / "web" / "js" / "controls.js").read_text(encoding="utf-8")
    body = js[js.index("wireGains() {"):js.index("this.gainsInEffect = null")]
    keys = re.findall(r"^\s+(\w+): field\(", body, flags=re.M)
    assert tuple(keys) == GAIN_NAMES
    assert not re.search(r"\b(lo|hi):\s*[-\d.]", body), "a hard-coded gain limit"
    assert not re.search(r"\bunit:\s*\"[^\"]", body), "a hard-coded gain unit"


def test_trajectory_types_are_defined_once():
    from server.api_models import TRAJECTORY_MODELS
    from server.planning import TRAJECTORY_TYPES

    assert tuple(TRAJECTORY_MODELS) == TRAJECTORY_TYPES
    for kind, model in TRAJECTORY_MODELS.items():
        assert model.model_fields["type"].annotation.__args__ == (kind,)



def test_the_dashboards_trajectory_and_shaper_choices_are_the_servers():
    """The dashboard's form has one fieldset per trajectory type, so its choices are written in
    web/index.html; they must be exactly the server's (a type added to the API without a form,
    or a form for a type the API lacks, fails here)."""
    from server.planning import TRAJECTORY_TYPES

    html = (Path(__file__).resolve().parents[1] / "web" / "index.html").read_text()

    def options(select_id: str) -> list[str]:
        block = re.search(rf'<select id="{select_id}">(.*?)</select>', html, re.S)
        assert block, select_id
        return re.findall(r'<option value="([^"]+)"', block.group(1))

    assert options("traj-type") == list(TRAJECTORY_TYPES)
    assert options("traj-shaper") == list(tunables.SHAPER_KINDS)
    fieldsets = re.findall(r'<fieldset class="traj-fields" data-type="([^"]+)"', html)
    assert sorted(fieldsets) == sorted(TRAJECTORY_TYPES)
