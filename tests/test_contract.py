"""The public interface cannot change by accident (issue 11, section 4).

The contract -- every REST path and method with its parameters, body and reply fields and their
types; every ``flexrig`` command and its flags; the ``simulate --record`` CSV header; the
WebSocket hello's fields -- is extracted from the code by ``tests/contract/extract.py`` (its
docstring says exactly what is recorded and how it is normalised) and compared with the
snapshot committed in ``tests/contract/*.json``. A removal or a change fails, naming what was
removed or changed; an addition passes with a warning that the snapshot can be updated. After a
deliberate change (or to take in additions) write the snapshot with::

    python3 -m tests.contract --update

The keys of the CLI's ``--json`` results come from their typed schemas
(``server/cli_results.py``, snapshot ``cli_json.json``), which the CLI checks every result
against before printing it. Reply fields that the HTTP schema declares as plain objects are
recorded as ``object`` in ``http.json``; their fields are pinned through the loop's typed
messages (``loop_messages.json``). Nothing here runs a loop, a server or a kernel.
"""

from __future__ import annotations

import copy
import json
import warnings

import pytest
from contract import extract

UPDATE = "python3 -m tests.contract --update"


def breaking_message(name: str, snapshot: dict, current: dict
                     ) -> tuple[str | None, list[extract.Difference]]:
    """What fails (every removal and change, named; None if nothing) and the additions."""
    differences = extract.compare(snapshot, current, name)
    added = [d for d in differences if d.kind == "added"]
    broken = extract.breaking(differences)
    if not broken:
        return None, added
    lines = "\n  ".join(str(d) for d in broken)
    return (f"the public contract changed ({len(broken)} removed, changed or newly "
            f"required):\n  {lines}\n"
            f"If this is deliberate, update the snapshot: {UPDATE}"), added


def check(name: str, snapshot: dict, current: dict) -> list[extract.Difference]:
    """Raise AssertionError on a removal or change; return the additions."""
    message, added = breaking_message(name, snapshot, current)
    if message is not None:
        raise AssertionError(message)
    return added


@pytest.fixture(scope="module")
def current() -> dict[str, dict]:
    return extract.current()


@pytest.mark.parametrize("name", list(extract.SURFACES))
def test_contract_matches_snapshot(name, current):
    path = extract.HERE / name
    assert path.is_file(), f"no snapshot {path}; write it with {UPDATE}"
    message, added = breaking_message(name, extract.load_snapshot(name), current[name])
    if message is not None:
        pytest.fail(message, pytrace=False)
    if added:
        lines = "\n  ".join(str(d) for d in added)
        warnings.warn(f"{name}: {len(added)} addition(s) to the public contract, not yet in "
                      f"the snapshot (update it with {UPDATE}):\n  {lines}", stacklevel=1)


@pytest.mark.parametrize("name", list(extract.SURFACES))
def test_snapshot_files_are_normalised(name):
    """Sorted keys, indent 1, a newline at the end: as the update command writes them."""
    text = (extract.HERE / name).read_text(encoding="utf-8")
    assert text == extract.dumps(json.loads(text)), f"{name} was not written by {UPDATE}"


def test_snapshot_covers_every_surface(current):
    """What the snapshot holds is the interface (a sample of each surface)."""
    http, cli = current["http.json"], current["cli.json"]
    assert {"GET /api/gains", "PUT /api/gains", "POST /api/trajectories",
            "GET /api/health"} <= set(http)
    assert http["PUT /api/gains"]["auth"] == "bearer" and http["GET /api/gains"]["auth"] == "none"
    assert http["PUT /api/gains"]["body"]["fields"]["P"] == {"type": "null|number",
                                                            "required": False}
    line = http["POST /api/trajectories"]["body"]["variants"]["line"]["fields"]
    assert line["end"] == {"type": "tuple[number,number]", "required": True}
    assert http["GET /api/health"]["reply"]["200"]["fields"]["ok"]["type"] == "boolean"
    assert {"flexrig simulate", "flexrig serve", "flexrig modes"} <= set(cli)
    assert cli["flexrig simulate"]["--seed"]["default"] == 0
    header = current["record_csv.json"]["flexrig simulate --record"]
    assert header["t"] == 0 and {"kappa1_meas", "ee_x_gaugefree", "s1_corr"} <= set(header)
    hello = current["websocket.json"]["/ws/telemetry hello"]["fields"]
    assert hello["schema"] == {"type": "integer"} and "channels" in hello


# ----------------------------------------------------------------------------- the rule


def test_an_entry_removed_now_fails_naming_it(current):
    snapshot = current["http.json"]
    now = copy.deepcopy(snapshot)
    del now["GET /api/gains"]
    del now["PUT /api/gains"]["body"]["fields"]["K"]
    with pytest.raises(AssertionError) as err:
        check("http.json", snapshot, now)
    message = str(err.value)
    assert "removed: http.json > GET /api/gains (was" in message
    assert "removed: http.json > PUT /api/gains > body > fields > K (was" in message
    assert UPDATE in message


def test_a_changed_type_fails_naming_old_and_new(current):
    snapshot = current["http.json"]
    now = copy.deepcopy(snapshot)
    now["GET /api/gains"]["reply"]["200"]["fields"]["P"]["type"] = "string"
    now["POST /api/controller"]["body"]["fields"]["enabled"]["required"] = False
    with pytest.raises(AssertionError) as err:
        check("http.json", snapshot, now)
    message = str(err.value)
    assert ('changed: http.json > GET /api/gains > reply > 200 > fields > P > type: '
            '"null|number" -> "string"') in message
    assert ("changed: http.json > POST /api/controller > body > fields > enabled > required: "
            "true -> false") in message


def test_additions_pass_and_are_reported(current):
    snapshot = current["http.json"]
    now = copy.deepcopy(snapshot)
    now["GET /api/version"] = {"auth": "none", "reply": {"200": {"type": "object"}}}
    now["PUT /api/gains"]["body"]["fields"]["Z"] = {"type": "null|number", "required": False}
    now["POST /api/controller"]["body"]["fields"]["mode"]["enum"].append("new-mode")
    added = check("http.json", snapshot, now)
    assert sorted(d.where for d in added) == [
        "http.json > GET /api/version",
        "http.json > POST /api/controller > body > fields > mode > enum > 'new-mode'",
        "http.json > PUT /api/gains > body > fields > Z"]


def test_a_new_required_request_field_fails_but_a_new_reply_field_passes(current):
    snapshot = current["http.json"]
    now = copy.deepcopy(snapshot)
    now["PUT /api/gains"]["body"]["fields"]["Z"] = {"type": "number", "required": True}
    now["PUT /api/gains"]["reply"]["200"]["fields"]["Z"] = {"type": "number", "required": True}
    with pytest.raises(AssertionError, match=r"added: .*PUT /api/gains > body > fields > Z"):
        check("http.json", snapshot, now)
    del now["PUT /api/gains"]["body"]["fields"]["Z"]
    added = check("http.json", snapshot, now)
    assert [d.where for d in added] == ["http.json > PUT /api/gains > reply > 200 > fields > Z"]


def test_cli_flags_and_choices(current):
    snapshot = current["cli.json"]
    now = copy.deepcopy(snapshot)
    del now["flexrig simulate"]["--record"]
    now["flexrig modes"]["--family"]["choices"].remove("clamped")
    now["flexrig stability-map"]["--settle-hold"]["default"] = 30.0
    now["flexrig bench"]["--warmup"] = {"option_strings": ["--warmup"], "action": "store"}
    with pytest.raises(AssertionError) as err:
        check("cli.json", snapshot, now)
    message = str(err.value)
    assert "removed: cli.json > flexrig simulate > --record" in message
    assert "removed: cli.json > flexrig modes > --family > choices > 'clamped'" in message
    assert "changed: cli.json > flexrig stability-map > --settle-hold > default: 20.0 -> 30.0" \
        in message
    assert "--warmup" not in message  # an addition


def test_csv_columns_keep_their_positions(current):
    snapshot = current["record_csv.json"]
    header = snapshot["flexrig simulate --record"]
    columns = sorted(header, key=header.get)
    appended = copy.deepcopy(snapshot)
    appended["flexrig simulate --record"]["extra"] = len(columns)
    assert [d.where for d in check("record_csv.json", snapshot, appended)] == [
        "record_csv.json > flexrig simulate --record > extra"]
    swapped = copy.deepcopy(snapshot)
    first, second = columns[1], columns[2]
    swapped["flexrig simulate --record"][first] = 2
    swapped["flexrig simulate --record"][second] = 1
    with pytest.raises(AssertionError, match=f"changed: .* > {first}: 1 -> 2"):
        check("record_csv.json", snapshot, swapped)


def test_numbers_compare_by_value_but_not_booleans():
    assert extract.compare({"a": 1}, {"a": 1.0}) == []
    assert [d.kind for d in extract.compare({"a": 1}, {"a": True})] == ["changed"]
    assert [d.kind for d in extract.compare({"a": None}, {"a": ["x"]})] == ["changed"]


def test_openapi_normalisation_of_parameters_refs_and_unions():
    """Parameters (none in the API today), nested models, unions and tuples, on a small app."""
    from fastapi import FastAPI
    from pydantic import BaseModel

    class Inner(BaseModel):
        x: float

    class Reply(BaseModel):
        inner: Inner
        items: list[Inner] = []
        pair: tuple[int, int] | None = None

    app = FastAPI()

    @app.get("/things/{thing_id}", response_model=Reply)
    def thing(thing_id: int, q: str | None = None, n: int = 3) -> dict:
        return {}

    entry = extract.normalise_openapi(app.openapi())["GET /things/{thing_id}"]
    assert entry["auth"] == "none"
    assert entry["path"] == {"thing_id": {"type": "integer", "required": True}}
    assert entry["query"] == {"q": {"type": "null|string", "required": False},
                              "n": {"type": "integer", "required": False}}
    fields = entry["reply"]["200"]["fields"]
    assert fields["inner"] == {"type": "object", "required": True,
                               "fields": {"x": {"type": "number", "required": True}}}
    assert fields["items"] == {"type": "array[object]", "required": False,
                               "items": {"fields": {"x": {"type": "number", "required": True}}}}
    assert fields["pair"] == {"type": "null|tuple[integer,integer]", "required": False}


def test_a_channel_dropped_from_a_group_or_a_message_field_removed_fails(current):
    ws = copy.deepcopy(current["websocket.json"])
    groups = next(v for k, v in ws.items() if k.endswith("channel groups"))
    groups["error"]["members"].remove("err_des_true")
    with pytest.raises(AssertionError, match=r"removed: .*error > members > 'err_des_true'"):
        check("websocket.json", current["websocket.json"], ws)
    msgs = copy.deepcopy(current["loop_messages.json"])
    del msgs["LoopStats"]["fields"]["heartbeat_age_s"]
    with pytest.raises(AssertionError, match=r"removed: .*LoopStats > fields > heartbeat_age_s"):
        check("loop_messages.json", current["loop_messages.json"], msgs)
    msgs = copy.deepcopy(current["loop_messages.json"])
    msgs["LoopStats"]["fields"]["new_counter"] = {"type": "int", "required": True}
    assert [d.where for d in check("loop_messages.json", current["loop_messages.json"], msgs)
            ] == ["loop_messages.json > LoopStats > fields > new_counter"]


def test_cli_json_keys_are_pinned_from_the_schemas(current):
    snapshot = current["cli_json.json"]
    metrics = snapshot["flexrig simulate"]["SimulateResult"]
    assert {"ee_est_error_rms_mm", "tracking_rms_mm", "trajectory"} <= set(metrics)
    assert metrics["trajectory"]["type"] == "object" and "LineEcho" in metrics["trajectory"][
        "variants"]
    assert set(snapshot) == {"flexrig modes", "flexrig simulate", "flexrig compare-models",
                             "flexrig stability-map", "flexrig bench", "flexrig figures"}
    now = copy.deepcopy(snapshot)
    del now["flexrig simulate"]["SimulateResult"]["ee_est_error_rms_mm"]
    now["flexrig bench"]["BenchResult"]["repeats"]["type"] = "number"
    now["flexrig modes"]["ModesResult"]["extra_key"] = {"required": False, "type": "string"}
    with pytest.raises(AssertionError) as err:
        check("cli_json.json", snapshot, now)
    message = str(err.value)
    assert "removed: cli_json.json > flexrig simulate > SimulateResult > ee_est_error_rms_mm" \
        in message
    assert 'changed: cli_json.json > flexrig bench > BenchResult > repeats > type: ' \
        '"integer" -> "number"' in message
    assert "extra_key" not in message  # an addition passes


def test_the_cli_refuses_to_print_a_result_its_schema_does_not_hold():
    import argparse

    from server import cli

    args = argparse.Namespace(_parser=argparse.ArgumentParser(prog="flexrig modes"))
    good = {"frequencies_hz": [2.49, float("nan")], "damping_ratios": [0.01], "family": "pinned",
            "n_modes": 1}
    assert json.loads(cli._json_result(args, good))["frequencies_hz"] == [2.49, None]
    with pytest.raises(RuntimeError, match="key 'n_modes' missing"):
        cli._json_result(args, {k: v for k, v in good.items() if k != "n_modes"})
    with pytest.raises(RuntimeError, match="'mode_count' is not in the schema ModesResult"):
        cli._json_result(args, good | {"mode_count": 1})
    with pytest.raises(RuntimeError, match="family: expected string"):
        cli._json_result(args, good | {"family": 3})
