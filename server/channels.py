"""The one channel table: every telemetry channel's name, where it lives (a column of the
shared-memory ring and/or a field of the WebSocket frames), its unit, its type, its WebSocket
group, its legend label and the dashboard chart that draws it.

Everything else derives from :data:`CHANNELS`: the ring's columns
(:data:`server.telemetry.TELEMETRY_CHANNELS`, :data:`~server.telemetry.CHANNEL_INDEX`), the
WebSocket channel groups and integer fields (:data:`server.ws.WS_CHANNELS`,
:data:`~server.ws.INT_FIELDS`), and the dashboard's charts and legends, which the hello message
carries as ``channel_table`` (:func:`channel_table`, ``docs/telemetry.md``).

Units are the SI units the ring stores and the frames carry (m, 1/m, rad, ...). ``display``
says how the dashboard shows a charted channel: ``unit`` and ``scale`` (the value times
``scale`` is in ``unit``: tracking errors and drive corrections in mm) and ``digits``.

No numba, no numpy: the web side and the tests import this module cheaply.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

#: Version of the WebSocket protocol (the hello's ``protocol``): 2 added ``channel_table`` and
#: the ``err_est`` field of the ``error`` group to schema 1 (additions only). The one version a
#: client compares; it counts additions, so a client of version n works with any later one.
PROTOCOL_VERSION = 2
#: The hello's ``schema``: the first protocol's version number, frozen at 1 and kept only
#: because clients written against protocol 1 read it (a public field is never removed).
SCHEMA_VERSION = 1

MAX_DRAWN_MODES = 10  # estimator_core.model.modes.MAX_MODES
LOOP_MODES: tuple[str, ...] = ("idle", "running", "fault")  # loop_mode_code
#: Channel types: a float; an integer; an integer code naming an entry of ``codes``.
KINDS = ("float", "int", "code")


@dataclass(frozen=True)
class Display:
    """How the dashboard shows a channel: value x ``scale`` in ``unit``, ``digits`` decimals."""

    unit: str
    scale: float = 1.0
    digits: int = 4


@dataclass(frozen=True)
class Channel:
    """One channel. ``ring``: a column of the telemetry ring. ``group``: the WebSocket group
    whose frames carry it (None: not sent). ``source``: for a WebSocket field that is not a
    ring column of its own name, the ring column it is copied from, or a description of how
    the hub computes it (``derived``). ``codes``: names of the values of a ``code`` channel
    (a tuple, or the name of the hello's list that holds them). ``chart`` / ``role`` /
    ``index``: the dashboard chart drawing it (legend order = table order within a chart),
    the series' role (des / meas / est / true / corr / est_error: its style) and its gauge
    or drive number."""

    name: str
    unit: str = ""
    kind: str = "float"
    group: str | None = None
    label: str = ""
    ring: bool = True
    source: str | None = None
    derived: bool = False
    codes: tuple[str, ...] | str | None = None
    chart: str | None = None
    role: str | None = None
    index: int | None = None
    display: Display | None = None

    def to_json(self, controller_modes: list[str] | None = None) -> dict[str, Any]:
        codes = self.codes
        if codes == "controller_modes":
            codes = list(controller_modes or [])
        elif codes is not None:
            codes = list(codes)
        out: dict[str, Any] = {
            "name": self.name, "unit": self.unit, "type": self.kind, "group": self.group,
            "label": self.label or self.name, "ring": self.ring, "derived": self.derived,
            "source": self.source, "codes": codes, "chart": self.chart, "role": self.role,
            "index": self.index,
            "display": None if self.display is None else
            {"unit": self.display.unit, "scale": self.display.scale,
             "digits": self.display.digits}}
        return out


_MM = Display("mm", 1000.0, 3)
_KAPPA = Display("1/m", 1.0, 4)
_POS = Display("m", 1.0, 4)
_NIS = Display("", 1.0, 4)


def _ee(which: str, role: str, label: str) -> tuple[Channel, ...]:
    return tuple(Channel(f"ee_{which}_{a}", "m", group="ee", label=f"{label} {a}", chart="xy",
                         role=role, display=Display("m", 1.0, 3)) for a in ("x", "y"))


def _kappa() -> tuple[Channel, ...]:
    # ring/frame order: meas 1..3, est 1..3, true 1..3; legend order (chart_order): per gauge
    return tuple(Channel(f"kappa_{w}_{i}", "1/m", group="kappa", label=f"{w} {i}",
                         chart="curvature", role=w, index=i, display=_KAPPA)
                 for w in ("meas", "est", "true") for i in (1, 2, 3))


def _drives(role: str, group: str, display: Display) -> tuple[Channel, ...]:
    """Drive 1 and 2 of one quantity (measured, estimated or the controller's correction)."""
    return tuple(Channel(f"s{i}_{role}", "m", group=group, label=f"s{i} {role}", chart="drives",
                         role=role, index=i, display=display) for i in (1, 2))


def _shape() -> tuple[Channel, ...]:
    true = (Channel("s1_true", "m", group="shape", label="s1 true"),
            Channel("s2_true", "m", group="shape", label="s2 true"),
            Channel("alpha1_true", "rad", group="shape", label="alpha1 true"),
            Channel("alpha2_true", "rad", group="shape", label="alpha2 true"),
            *(Channel(f"qe_true_{i}", "1", group="shape", label=f"qe {i} true")
              for i in range(1, MAX_DRAWN_MODES + 1)))
    est = (Channel("alpha1_est", "rad", group="shape", label="alpha1 est"),
           Channel("alpha2_est", "rad", group="shape", label="alpha2 est"),
           *(Channel(f"qe_est_{i}", "1", group="shape", label=f"qe {i} est")
             for i in range(1, MAX_DRAWN_MODES + 1)))
    return true + est


#: The channel table. Ring columns in ring order (the order is the ring layout); then the
#: WebSocket fields the hub computes.
CHANNELS: tuple[Channel, ...] = (
    Channel("k", "1", "int", label="sample index"),
    Channel("t", "s", label="t"),
    *_ee("des", "des", "desired"), *_ee("est", "est", "estimated"),
    *_ee("true", "true", "true"),
    Channel("err_est", "m", group="error", label="|est − des|", chart="error", role="est",
            display=_MM),
    Channel("err_true", "m", label="|true − des|"),
    *_kappa(),
    *_drives("meas", "drives", _POS), *_drives("est", "drives", _POS),
    *_drives("corr", "corrections", _MM),
    Channel("controller_enabled", "", "int", group="controller", label="controller on"),
    Channel("controller_mode_code", "", "code", group="controller", label="controller mode",
            codes="controller_modes"),
    Channel("flags", "", "int", group="controller", label="flags"),
    Channel("nis", "1", group="consistency", label="NIS", chart="nis", role="meas",
            display=_NIS),
    Channel("nees", "1", group="consistency", label="NEES"),
    Channel("estimator_flags", "", "int", group="consistency",
            label="estimator fault flags (estimator_core.estimation.fault_detection.FF_*)"),
    Channel("loop_mode_code", "", "code", group="loop", label="loop mode", codes=LOOP_MODES),
    *_shape(),
    # computed by the hub from ring columns (not ring columns of their own)
    Channel("err_est_true", "m", group="error", label="|est − true| (estimation error)",
            ring=False, derived=True, source="hypot(ee_est - ee_true)", chart="error",
            role="est_error", display=_MM),
    Channel("err_des_true", "m", group="error", label="|true − des|", ring=False,
            source="err_true", chart="error", role="true", display=_MM),
)

#: Legend order of the charted channels where it differs from the table order.
_CHART_ORDER = {
    "error": ("err_est", "err_des_true", "err_est_true"),
    "curvature": tuple(f"kappa_{w}_{i}" for i in (1, 2, 3) for w in ("meas", "est", "true")),
}

#: WebSocket groups in their order (the hello's ``channels``).
WS_GROUPS: tuple[str, ...] = ("ee", "error", "kappa", "drives", "corrections", "controller",
                              "consistency", "loop", "shape")
#: WebSocket field order within a group where it differs from the table order.
_GROUP_ORDER = {"error": ("err_est_true", "err_des_true", "err_est")}

BY_NAME: dict[str, Channel] = {c.name: c for c in CHANNELS}


def _check() -> None:
    assert len(BY_NAME) == len(CHANNELS), "duplicate channel names"
    for c in CHANNELS:
        assert c.kind in KINDS, c
        assert c.group is None or c.group in WS_GROUPS, c
        assert (c.kind == "code") == (c.codes is not None), c
        assert c.ring or c.source is not None, f"{c.name}: neither a ring column nor derived"
    for names in (*_CHART_ORDER.values(), *_GROUP_ORDER.values()):
        assert all(n in BY_NAME for n in names)


_check()

RING_COLUMNS: tuple[str, ...] = tuple(c.name for c in CHANNELS if c.ring)


def group_fields(group: str) -> tuple[str, ...]:
    names = [c.name for c in CHANNELS if c.group == group]
    order = _GROUP_ORDER.get(group)
    return tuple(order) if order is not None and set(order) == set(names) else tuple(names)


WS_GROUP_FIELDS: dict[str, tuple[str, ...]] = {g: group_fields(g) for g in WS_GROUPS}
#: WebSocket fields sent as integers (ints and codes).
INT_CHANNELS = frozenset(c.name for c in CHANNELS if c.group and c.kind in ("int", "code"))


def charted_order() -> list[str]:
    """The charted channels, grouped by chart, each chart in its legend order."""
    out: list[str] = []
    for chart in dict.fromkeys(c.chart for c in CHANNELS if c.chart):
        names = [c.name for c in CHANNELS if c.chart == chart]
        order = _CHART_ORDER.get(chart)
        out += list(order) if order is not None and set(order) == set(names) else names
    return out


def channel_table(controller_modes: list[str] | None = None) -> list[dict[str, Any]]:
    """The table as the hello carries it (``channel_table``): the WebSocket fields (ring
    columns never sent are left out), charted channels first in legend order."""
    sent = [c for c in CHANNELS if c.group is not None or c.name == "t"]
    first = charted_order()
    rank = {n: i for i, n in enumerate(first)}
    sent.sort(key=lambda c: rank.get(c.name, len(first)))
    return [c.to_json(controller_modes) for c in sent]
