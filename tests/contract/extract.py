"""The public contract of flexrig, extracted from the code into normalised JSON, and the rule
that compares a current contract with its committed snapshot.

Surfaces (one snapshot file each, in this folder; :data:`SURFACES`):

* ``http.json`` -- every REST path and method (``"GET /api/gains"``) from the FastAPI app's
  OpenAPI schema (:func:`server.app.create_app`, never started: no loop process): ``auth``
  (``bearer`` or ``none``), the parameters by place (``path``, ``query``, ``header``,
  ``cookie``; none today), the JSON ``body`` and the ``reply`` per status code, every ``$ref``
  resolved. A schema node is ``{"type": ...}``
  plus, where they apply, ``fields`` (object properties, each with ``required``), ``variants``
  (a discriminated union, by tag), ``items`` (an array's element when it is an object),
  ``enum`` and ``const``. Type names: ``number``, ``integer``, ``string``, ``boolean``,
  ``object``, ``null``, ``any``, ``array[T]``, ``tuple[T,U]`` (fixed-length array), unions
  ``null|T`` (``null`` first, the others sorted). Titles, descriptions, defaults, bounds and
  schema names are left out: they are text or values, not shape, and change with pydantic or
  FastAPI versions. Many reply fields are declared ``dict[str, Any]`` today and recorded as
  ``object`` here; their fields are pinned through the loop's typed messages
  (``loop_messages.json``).
* ``cli.json`` -- every ``flexrig`` command (``"flexrig simulate"``) and its options from
  :func:`server.cli.build_parser` (nothing is run): option strings, action, value type (the
  converter's function name without its leading underscore; ``string`` without one), choices,
  nargs, required, default. ``-h/--help`` is left out.
* ``record_csv.json`` -- the ``flexrig simulate --record`` CSV header, column -> position, from
  :func:`server.cli.record_columns` applied to a two-sample stand-in of the runs it reads (the
  code that defines the columns runs; no simulation).
* ``websocket.json`` -- the ``/ws/telemetry`` hello message's fields and their JSON types, from
  :func:`server.ws.hello_message` fed by a hub that is built but not started
  (:meth:`server.ws.TelemetryHub.describe`; no server). An array whose value is empty in a fresh
  hub (``recent_events``) is recorded as ``array``. Also the fields of every channel group
  (``members``, as a set) and every row of the channel table (unit, type, group, code names)
  from :mod:`server.channels`.
* ``loop_messages.json`` -- the fields of the loop's typed messages whose contents reach
  clients (:mod:`server.protocol`: ``LoopStats``, ``LoopState``, motion summaries, replies,
  ``Event``): per type, each field's annotation and whether it is required.

* ``cli_json.json`` -- the keys of every ``--json`` result of the CLI, with their types and
  whether they are always there, from the typed result schemas in :mod:`server.cli_results`
  (``TypedDict`` per command and variant; nothing runs). The CLI checks every result it
  prints against these schemas, so the snapshot pins what scripts read, not what one run
  printed.

The rule (:func:`compare`): the snapshot and the current contract are walked together. A key of
the snapshot missing now is *removed*; a value that differs is *changed* (``enum``,
``choices``, ``option_strings`` and ``members`` are compared as sets: a value gone is
*removed*, a new one an addition); a key that is new now is an *addition*. Removals, changes
and a new *required* request field or CLI flag fail the test; other additions pass, and the
test warns that the snapshot can be updated. Update (writes every file, additions and
deliberate changes alike)::

    python3 -m tests.contract --update

``python3 -m tests.contract`` without ``--update`` prints the differences and exits 1 on a
removal or change.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from types import SimpleNamespace
from typing import Any

HERE = Path(__file__).resolve().parent
SET_KEYS = frozenset({"enum", "choices", "option_strings", "members"})
HTTP_METHODS = ("get", "put", "post", "delete", "patch", "options", "head", "trace")
PARAMETER_PLACES = ("path", "query", "header", "cookie")


# ----------------------------------------------------------------------------- comparison


@dataclass(frozen=True)
class Difference:
    kind: str  # "removed", "changed" or "added"
    where: str  # e.g. "http.json > GET /api/gains > reply > 200 > fields > P > type"
    old: Any = None
    new: Any = None

    def __str__(self) -> str:
        if self.kind == "changed":
            return f"changed: {self.where}: {_show(self.old)} -> {_show(self.new)}"
        if self.kind == "removed":
            return f"removed: {self.where} (was {_show(self.old)})"
        return f"added: {self.where} = {_show(self.new)}"


def _show(value: Any) -> str:
    text = json.dumps(value, sort_keys=True)
    return text if len(text) <= 120 else text[:117] + "..."


def compare(snapshot: Any, current: Any, where: str = "") -> list[Difference]:
    """Every difference between a snapshot and the current contract (module docstring)."""
    if isinstance(snapshot, dict) and isinstance(current, dict):
        out: list[Difference] = []
        for key in snapshot:
            at = f"{where} > {key}" if where else str(key)
            if key not in current:
                out.append(Difference("removed", at, old=snapshot[key]))
            elif key in SET_KEYS and isinstance(snapshot[key], list) \
                    and isinstance(current[key], list):
                out += [Difference("removed", f"{at} > {v!r}", old=v)
                        for v in snapshot[key] if v not in current[key]]
                out += [Difference("added", f"{at} > {v!r}", new=v)
                        for v in current[key] if v not in snapshot[key]]
            else:
                out += compare(snapshot[key], current[key], at)
        for key in current:
            if key not in snapshot:
                at = f"{where} > {key}" if where else str(key)
                out.append(Difference("added", at, new=current[key]))
        return out
    if snapshot != current or type(snapshot) is not type(current) \
            and not {type(snapshot), type(current)} <= {int, float}:
        return [Difference("changed", where, old=snapshot, new=current)]
    return []


def _new_requirement(d: Difference) -> bool:
    """An added request field, parameter or CLI flag that is required: existing clients and
    scripts do not send it, so it breaks them like a removal (replies may gain anything)."""
    return (d.kind == "added" and isinstance(d.new, dict) and d.new.get("required") is True
            and d.where.startswith(("http.json", "cli.json")) and " > reply" not in d.where)


def breaking(differences: list[Difference]) -> list[Difference]:
    """The removals, the changes and the new requirements (what fails the test)."""
    return [d for d in differences if d.kind != "added" or _new_requirement(d)]


# ----------------------------------------------------------------------------- HTTP


def http_contract() -> dict[str, Any]:
    """Every operation of the REST API, normalised (module docstring)."""
    from server.app import create_app
    from server.settings import Settings

    app = create_app(Settings(viser_port=0))  # nothing starts before the app's lifespan
    return normalise_openapi(app.openapi())


def normalise_openapi(schema: dict[str, Any]) -> dict[str, Any]:
    components = schema.get("components", {}).get("schemas", {})
    resolve = _Resolver(components)
    out: dict[str, Any] = {}
    for path, operations in schema.get("paths", {}).items():
        for method, op in operations.items():
            if method not in HTTP_METHODS:
                continue
            entry: dict[str, Any] = {"auth": _auth(op, schema)}
            for place in PARAMETER_PLACES:
                params = {p["name"]: {**resolve.node(p.get("schema", {})),
                                      "required": bool(p.get("required", False))}
                          for p in op.get("parameters", ()) if p.get("in") == place}
                if params:
                    entry[place] = params
            body = op.get("requestBody")
            if body is not None:
                entry["body"] = {**_content(body.get("content", {}), resolve),
                                 "required": bool(body.get("required", False))}
            entry["reply"] = {str(code): _content(r.get("content", {}), resolve)
                              for code, r in op.get("responses", {}).items()}
            out[f"{method.upper()} {path}"] = entry
    return out


def _auth(op: dict[str, Any], schema: dict[str, Any]) -> str:
    security = op.get("security", schema.get("security"))
    if not security:
        return "none"
    schemes = schema.get("components", {}).get("securitySchemes", {})
    names = set()
    for requirement in security:
        for name in requirement:
            s = schemes.get(name, {})
            names.add(str(s.get("scheme") or s.get("type") or name).lower())
    return "|".join(sorted(names))


def _content(content: dict[str, Any], resolve: _Resolver) -> dict[str, Any]:
    if not content:
        return {"type": "empty"}
    if "application/json" in content:
        return resolve.node(content["application/json"].get("schema", {}))
    return {"type": "|".join(sorted(content))}  # another media type: its name


class _Resolver:
    """JSON-schema nodes of an OpenAPI document as normalised nodes, ``$ref`` resolved."""

    def __init__(self, components: dict[str, Any]):
        self.components = components

    def deref(self, s: dict[str, Any], seen: tuple[str, ...] = ()) -> tuple[dict, tuple]:
        while "$ref" in s:
            name = s["$ref"].rsplit("/", 1)[-1]
            if name in seen:
                return {"type": "object", "recursive": name}, seen
            seen = (*seen, name)
            s = self.components[name]
        if "allOf" in s and len(s["allOf"]) == 1:
            return self.deref(s["allOf"][0], seen)
        return s, seen

    def node(self, s: dict[str, Any], seen: tuple[str, ...] = ()) -> dict[str, Any]:
        s, seen = self.deref(s, seen)
        if "recursive" in s:
            return dict(s)
        if "anyOf" in s or "oneOf" in s:
            return self._union(s, seen)
        t = s.get("type")
        if isinstance(t, list):  # OpenAPI 3.1: "type": ["number", "null"]
            members = [{**s, "type": m} for m in t]
            return self._union({"anyOf": members}, seen)
        if "const" in s:
            return {"type": t or _json_type(s["const"]), "const": s["const"]}
        out: dict[str, Any]
        if t == "array":
            out = self._array(s, seen)
        elif t == "object" or "properties" in s:
            out = {"type": "object"}
            props = s.get("properties", {})
            if props:
                required = set(s.get("required", ()))
                out["fields"] = {name: {**self.node(p, seen), "required": name in required}
                                 for name, p in props.items()}
        else:
            out = {"type": t or "any"}
        if "enum" in s:
            out["enum"] = list(s["enum"])
        if s.get("nullable"):  # OpenAPI 3.0
            out["type"] = _union_name(["null", out["type"]])
        return out

    def _array(self, s: dict[str, Any], seen: tuple[str, ...]) -> dict[str, Any]:
        if "prefixItems" in s:
            items = [self.node(i, seen) for i in s["prefixItems"]]
            if all(set(i) == {"type"} for i in items):
                return {"type": f"tuple[{','.join(i['type'] for i in items)}]"}
            return {"type": "tuple", "items": items}
        if "items" not in s:
            return {"type": "array"}
        item = self.node(s["items"], seen)
        out = {"type": f"array[{item['type']}]"}
        rest = {k: v for k, v in item.items() if k != "type"}
        if rest:
            out["items"] = rest
        return out

    def _union(self, s: dict[str, Any], seen: tuple[str, ...]) -> dict[str, Any]:
        members = s.get("anyOf", s.get("oneOf", ()))
        rest = [m for m in members if self.deref(m, seen)[0].get("type") != "null"]
        nullable = len(rest) < len(members)
        discriminator = s.get("discriminator")
        if discriminator and discriminator.get("mapping"):
            variants = {tag: self.node({"$ref": ref}, seen)
                        for tag, ref in discriminator["mapping"].items()}
            out = {"type": "object", "discriminator": discriminator["propertyName"],
                   "variants": {tag: {k: v for k, v in n.items() if k != "type"}
                                for tag, n in variants.items()}}
        elif len(rest) == 1:
            out = self.node(rest[0], seen)
        else:
            nodes = [self.node(m, seen) for m in rest]
            if all(set(n) == {"type"} for n in nodes):
                out = {"type": _union_name([n["type"] for n in nodes])}
            else:
                out = {"type": _union_name([n["type"] for n in nodes]),
                       "variants": {str(i): n for i, n in enumerate(nodes)}}
        if nullable:
            out["type"] = _union_name(["null", out["type"]])
        return out


def _union_name(types: list[str]) -> str:
    parts = {p for t in types for p in _split_union(t)}
    return "|".join((["null"] if "null" in parts else []) + sorted(parts - {"null"}))


def _split_union(t: str) -> list[str]:
    """``null|array[null|number]`` -> ``["null", "array[null|number]"]`` (top level only)."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(t):
        depth += ch == "["
        depth -= ch == "]"
        if ch == "|" and depth == 0:
            parts.append(t[start:i])
            start = i + 1
    parts.append(t[start:])
    return parts


def _json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, (list, tuple)):
        items = sorted({_json_type(v) for v in value})
        return f"array[{_union_name(items)}]" if items else "array"
    if isinstance(value, dict):
        return "object"
    raise TypeError(f"not a JSON value: {value!r}")


# ----------------------------------------------------------------------------- CLI


def cli_contract() -> dict[str, Any]:
    """Every ``flexrig`` command and its options, from the parser (nothing runs)."""
    from server.cli import PROG, build_parser

    parser = build_parser()
    out = {PROG: _options(parser)}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out[f"{PROG} {name}"] = _options(sub)
    return out


def _options(parser: argparse.ArgumentParser) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for a in parser._actions:
        if isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        longs = [o for o in a.option_strings if o.startswith("--")]
        key = (longs or a.option_strings or [a.dest])[0]
        out[key] = {"option_strings": list(a.option_strings), "action": _action_name(a),
                    "type": _type_name(a), "choices": _plain(a.choices), "nargs": a.nargs,
                    "required": bool(a.required), "default": _plain(a.default)}
    return out


def _action_name(action: argparse.Action) -> str:
    name = type(action).__name__.strip("_").removesuffix("Action")  # _StoreTrueAction
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower() or "custom"  # -> store_true


def _type_name(action: argparse.Action) -> str:
    if action.nargs == 0:  # store_true, store_const, count, ...
        return "none"
    converter: Callable | None = action.type
    builtin = {None: "string", str: "string", int: "integer", float: "number"}
    if converter in builtin:
        return builtin[converter]
    return getattr(converter, "__name__", type(converter).__name__).lstrip("_")


def _plain(value: Any) -> Any:
    """A JSON value (tuples as lists, sets sorted, other objects by their repr)."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (set, frozenset)):
        return sorted(_plain(v) for v in value)
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    return repr(value)


# ----------------------------------------------------------------------------- --record CSV


def record_csv_contract() -> dict[str, Any]:
    """The ``flexrig simulate --record`` header, column -> position."""
    import numpy as np

    from estimator_core.params import RigParameters
    from rig_emulator.loop.openloop import OpenLoopRun
    from server.cli import record_columns
    from server.studies.evaluation import EstimatedRun

    n, gauges = 2, len(RigParameters().gauge_positions)  # samples 0..n-1; the filters' 1..n-1

    def z(*shape: int) -> np.ndarray:
        return np.zeros(shape)

    # a stand-in of the runs record_columns reads (shapes as commented in their classes)
    run = OpenLoopRun(**{f.name: None for f in fields(OpenLoopRun)} | dict(
        ff=SimpleNamespace(ee_des=z(n, 2)), t=z(n), s_cmd=z(n, 2), s=z(n, 2), sd=z(n, 2),
        s_meas=z(n, 2), ee_true=z(n, 2), ee_vel_true=z(n, 2), kappa_true=z(n, gauges),
        kappa_meas=z(n, gauges), residual=z(n), drive_force=z(n, 2)))
    batch = SimpleNamespace(ee=z(n - 1, 2), ee_cov=z(n - 1, 4, 4), kappa=z(n - 1, gauges),
                            drives=z(n - 1, 2, 3), nis=z(n - 1))
    estimated = EstimatedRun(**{f.name: None for f in fields(EstimatedRun)} | dict(
        run=run, est=batch, gaugefree=batch, initial_ee=z(2), initial_cov=z(4, 4)))
    closed_loop = SimpleNamespace(corr=z(n, 3, 2))
    columns = list(record_columns(estimated, closed_loop))
    return {"flexrig simulate --record": {name: i for i, name in enumerate(columns)}}


# ----------------------------------------------------------------------------- WebSocket


def websocket_contract() -> dict[str, Any]:
    """The hello message's fields and their JSON types (a hub built, never started)."""
    from server import ws

    hub = ws.TelemetryHub(SimpleNamespace())  # no ring, no events: the defaults
    channels = ws.DEFAULT_CHANNELS
    hello = ws.hello_message(
        hub.describe(), client_id=1, fps=hub.default_fps, ack=False,
        subscribed=ws.ordered_channels(channels),
        fields=["t", *ws.FrameEncoder(channels, hub.ring_channels).fields], recent_events=[])
    from server.channels import channel_table

    groups = {name: {"members": list(fields)} for name, fields in ws.WS_CHANNELS.items()}
    rows = {row["name"]: {k: row[k] for k in ("unit", "type", "group", "codes")
                          if row.get(k) is not None}
            for row in channel_table(list(hub.describe().get("controller_modes") or []))}
    for row in rows.values():
        if "codes" in row:
            row["codes"] = {"members": list(row["codes"])}
    return {f"{ws.PATH} hello": {"fields": _value_fields(hello)},
            f"{ws.PATH} channel groups": groups,
            f"{ws.PATH} channel table": rows}


def loop_messages_contract() -> dict[str, Any]:
    """The fields of the loop's typed messages whose contents reach clients (``server.protocol``:
    the loop state and statistics in ``/api/state`` and ``/api/health``, motion summaries,
    replies and events): per type, its fields with their annotation and whether required."""
    import dataclasses

    from server import protocol

    out: dict[str, Any] = {}
    for cls in (protocol.LoopStats, protocol.LoopState, protocol.MotionSummary,
                protocol.PartSummary, protocol.Gains, protocol.ControllerState,
                protocol.ControllerStatus, protocol.EstimatorStatus, protocol.EstimatorTuning,
                protocol.TrajectoryStarted, protocol.Stopping, protocol.Reply, protocol.Event):
        out[cls.__name__] = {"fields": {
            f.name: {"type": str(f.type), "required": f.default is dataclasses.MISSING
                     and f.default_factory is dataclasses.MISSING}
            for f in dataclasses.fields(cls)}}
    return out


def _value_fields(obj: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in obj.items():
        entry: dict[str, Any] = {"type": _json_type(value)}
        if isinstance(value, dict) and value:
            entry["fields"] = _value_fields(value)
        out[str(key)] = entry
    return out


# ----------------------------------------------------------------------------- CLI --json


def cli_json_contract() -> dict[str, Any]:
    """The ``--json`` result schemas of every command (``server.cli_results``)."""
    from server.cli_results import contract

    return contract()


# ----------------------------------------------------------------------------- files


SURFACES: dict[str, Callable[[], dict[str, Any]]] = {
    "http.json": http_contract,
    "cli.json": cli_contract,
    "record_csv.json": record_csv_contract,
    "websocket.json": websocket_contract,
    "loop_messages.json": loop_messages_contract,
    "cli_json.json": cli_json_contract,
}


def dumps(contract: dict[str, Any]) -> str:
    return json.dumps(contract, indent=1, sort_keys=True, ensure_ascii=False) + "\n"


def load_snapshot(name: str, folder: Path = HERE) -> dict[str, Any]:
    return json.loads((folder / name).read_text(encoding="utf-8"))


def current() -> dict[str, dict[str, Any]]:
    """The current contract, per snapshot file."""
    return {name: extract() for name, extract in SURFACES.items()}


def main(argv: list[str] | None = None) -> int:
    """``python3 -m tests.contract [--update]``."""
    ap = argparse.ArgumentParser(prog="python3 -m tests.contract",
                                 description="Compare the public contract with its snapshot "
                                             "in tests/contract/, or write the snapshot.")
    ap.add_argument("--update", action="store_true",
                    help="write the current contract into the snapshot files")
    args = ap.parse_args(argv)
    now = current()
    if args.update:
        for name, contract in now.items():
            (HERE / name).write_text(dumps(contract), encoding="utf-8")
            print(f"wrote {HERE / name}")
        return 0
    failed = False
    for name, contract in now.items():
        path = HERE / name
        if not path.exists():
            print(f"{name}: no snapshot; write it with python3 -m tests.contract --update")
            failed = True
            continue
        diffs = compare(load_snapshot(name), contract, name)
        bad = breaking(diffs)
        for d in diffs:
            print(d, "(a new requirement)" if d in bad and d.kind == "added" else "")
        failed |= bool(bad)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
