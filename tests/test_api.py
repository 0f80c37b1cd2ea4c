"""The REST API (server/app.py) through the real app and the real loop process, the settings
(server/settings.py) and ``flexrig serve``'s start-up checks (server/serve.py).

One app (one loop process) for the whole module: its start compiles or loads the numba
kernels in the loop process (a minute or two on a fresh cache). No timed assertions: waits
poll the state with generous timeouts; trajectories are short (0.2 s, no hold) unless a test
needs one that is still running when the next request arrives. The last test stops the loop.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import signal
import socket

import pytest
from _support import wait_for as _wait_for
from fastapi.testclient import TestClient

from server.app import create_app
from server.cli import main
from server.settings import Settings, SettingsError
from server.telemetry import SAMPLE_RATE_HZ, TELEMETRY_CHANNELS

HOME = (0.40, 0.80)
NEAR = [0.45, 0.78]  # a reachable end a short line gets to in 0.2 s
TOKEN = "test-token-0123456789"
WAIT_S = 60.0
STABLE_STATE_KEYS = ("mode", "trajectory", "queue", "commanded_pose", "tail_pose",
                     "controller", "gains", "fault", "halted")


def line(end=NEAR, duration=0.2, **extra) -> dict:
    return {"type": "line", "end": list(end), "duration": duration, "hold": 0.0, **extra}


@pytest.fixture(scope="module")
def api():
    settings = Settings(host="127.0.0.1", port=8000, viser_port=0, speed=1.0, seed=0)
    with TestClient(create_app(settings)) as client:
        yield client



def wait_for(predicate, what: str, timeout: float = WAIT_S):
    return _wait_for(predicate, what, timeout)


def state(api) -> dict:
    r = api.get("/api/state")
    assert r.status_code == 200, r.text
    return r.json()


def wait_idle(api) -> dict:
    def idle():
        s = state(api)
        return s if s["mode"] == "idle" and s["trajectory"] is None and not s["queue"] else None

    return wait_for(idle, "the rig to be at rest")


def go_home(api) -> None:
    wait_idle(api)
    r = api.post("/api/home")
    assert r.status_code == 200, r.text
    s = wait_idle(api)
    assert s["commanded_pose"] == pytest.approx(HOME, abs=1e-4)  # the planner's tolerance


def snapshot(api) -> tuple[dict, dict]:
    """What a rejected request must not change: the state (without the sample counters and
    the loop statistics) and the gains."""
    s = state(api)
    stable = {key: s.get(key) for key in STABLE_STATE_KEYS}
    if s.get("mode") == "running":  # the desired position moves on during a motion
        stable.pop("commanded_pose", None)
    stable["estimator_tuning"] = (s.get("estimator") or {}).get("tuning")
    gains = api.get("/api/gains")
    assert gains.status_code == 200, gains.text
    return stable, gains.json()


def assert_error(r, status: int, *words: str) -> dict:
    """An error reply: the status, the documented body, a message naming ``words``."""
    assert r.status_code == status, r.text
    error = r.json()["error"]
    assert error["status"] == status
    assert isinstance(error["kind"], str) and error["kind"]
    message = error["message"]
    assert isinstance(message, str) and len(message) > 10
    for word in words:
        assert word.lower() in message.lower(), message
    return error


def post_raw(api, path: str, text: str):
    return api.post(path, content=text.encode(), headers={"content-type": "application/json"})


# ----------------------------------------------------------------------------- start-up


def test_starts_idle_at_home_with_the_loop_running(api):
    s = state(api)
    assert s["mode"] == "idle" and s["trajectory"] is None and s["queue"] == []
    assert s["commanded_pose"] == pytest.approx(HOME, abs=1e-9)
    assert s["tail_pose"] == pytest.approx(HOME, abs=1e-9)
    assert isinstance(s["k"], int) and s["k"] > 0
    assert s["t"] == pytest.approx(s["k"] / SAMPLE_RATE_HZ, abs=1e-3)
    for key in ("controller", "gains", "estimator", "loop"):
        assert isinstance(s[key], dict), key
    assert s["controller"]["enabled"] is False
    loop = s["loop"]
    assert loop["state"] == "running" and loop["pid"] > 0
    for key in ("rtf_last", "overruns", "lateness_p99_ms", "heartbeat_age_s", "sample_index"):
        assert key in loop
    later = wait_for(lambda: (n := state(api))["k"] > s["k"] and n, "the loop to advance")
    assert later["t"] > s["t"]


def test_starts_in_mode_paper_damping_switched_off_and_a_bare_toggle_keeps_the_mode(api):
    """Issue 10: at start {"enabled": true} without a mode switches on in the mode the
    service starts in (paper+damping, off), with that mode's gains; off keeps the mode."""
    s = state(api)
    assert s["controller"]["enabled"] is False and s["controller"]["mode"] == "paper+damping"
    assert s["view"] is None  # no 3D view in this app (--viser-port 0)
    gains = s["gains"]
    r = api.post("/api/controller", json={"enabled": True})
    assert r.status_code == 200, r.text
    assert r.json()["enabled"] is True and r.json()["mode"] == "paper+damping"
    c = state(api)["controller"]
    assert c["enabled"] is True and c["mode"] == "paper+damping"
    r = api.post("/api/controller", json={"enabled": False})
    assert r.status_code == 200, r.text
    assert r.json()["enabled"] is False and r.json()["mode"] == "paper+damping"
    s = state(api)
    assert s["controller"]["enabled"] is False and s["controller"]["mode"] == "paper+damping"
    assert s["gains"] == gains


def test_switching_on_in_mode_off_is_422_and_says_which_modes(api):
    r = api.post("/api/controller", json={"enabled": False, "mode": "off"})
    assert r.status_code == 200, r.text
    try:
        before = snapshot(api)
        error = assert_error(api.post("/api/controller", json={"enabled": True}), 422,
                             "mode 'off'", "paper+damping")
        assert error["kind"] == "rejected"
        assert snapshot(api) == before
    finally:
        r = api.post("/api/controller", json={"enabled": False, "mode": "paper+damping"})
        assert r.status_code == 200, r.text


def test_config_describes_the_server(api):
    r = api.get("/api/config")
    assert r.status_code == 200
    c = r.json()
    assert c["viser_port"] is None  # --viser-port 0: no 3D view
    assert c["token_required"] is False
    assert c["channels"] == list(TELEMETRY_CHANNELS)
    assert c["sample_rate_hz"] == SAMPLE_RATE_HZ
    assert c["loop"]["speed"] == 1.0 and c["loop"]["batch"] > 0 and c["loop"]["period_s"] > 0
    assert c["truth"] == "linear"  # the default (flexrig serve --truth, FLEXRIG_TRUTH)
    from estimator_core.tunables import CONTROLLER_TUNABLES  # the dashboard's limits

    for name, t in CONTROLLER_TUNABLES.items():
        assert c["gain_bounds"][name]["range"] == [t.bounds.lower, t.bounds.upper]
        assert c["gain_bounds"][name]["unit"] == t.unit
    assert c["gain_bounds"]["allow_unstable_max"] == CONTROLLER_TUNABLES["P"].unstable_bounds.upper


def test_changing_the_truth_through_the_api_is_refused_and_changes_nothing(api):
    """Issue 12: the truth model is fixed at start; a body that tries to set it is 422 saying
    so and how to restart, and nothing changes (not even the other, valid fields)."""
    before = snapshot(api)
    for method, path, body in (("PUT", "/api/estimator", {"truth": "exact"}),
                               ("PUT", "/api/gains", {"P": 9.0, "truth": "exact"}),
                               ("POST", "/api/controller", {"enabled": True,
                                                            "truth": "exact"})):
        error = assert_error(api.request(method, path, json=body), 422, "fixed",
                             "flexrig serve --truth exact", "FLEXRIG_TRUTH")
        assert error["kind"] == "validation"
        assert [e["field"] for e in error["errors"]] == ["truth"]
    error = assert_error(api.put("/api/config", json={"truth": "exact"}), 405, "GET",
                         "flexrig serve --truth exact")
    assert error["kind"] == "method_not_allowed"
    assert snapshot(api) == before
    assert api.get("/api/config").json()["truth"] == "linear"


def test_health_reports_a_fresh_heartbeat(api):
    r = api.get("/api/health")
    assert r.status_code == 200, r.text
    h = r.json()
    assert h["ok"] is True and h["loop_state"] == "running"
    assert 0.0 <= h["heartbeat_age_s"] <= h["max_heartbeat_age_s"]


def test_openapi_documents_every_endpoint(api):
    assert api.get("/docs").status_code == 200
    spec = api.get("/openapi.json").json()
    expected = {"/api/trajectories": "post", "/api/stop": "post", "/api/home": "post",
                "/api/fault/clear": "post",
                "/api/state": "get", "/api/gains": "put", "/api/controller": "post",
                "/api/estimator": "put", "/api/estimator/reset": "post",
                "/api/health": "get", "/api/config": "get"}
    for path, method in expected.items():
        assert method in spec["paths"][path], path
    assert "get" in spec["paths"]["/api/gains"]


def test_unknown_endpoint_and_method_are_json_errors(api):
    assert_error(api.get("/api/nothing"), 404, "/api/nothing")
    assert_error(api.get("/api/trajectories"), 405, "GET", "POST")


# ----------------------------------------------------------------------------- trajectories


def test_line_runs_to_its_end_and_reports_the_applied_sample(api):
    go_home(api)
    before = state(api)["k"]
    r = api.post("/api/trajectories", json=line())
    assert r.status_code == 200, r.text
    body = r.json()
    assert isinstance(body["k"], int) and body["k"] >= before
    assert body["trajectory"]["type"] == "line"
    assert body["trajectory"]["end"] == pytest.approx(NEAR)
    assert body["queued"] is False
    s = wait_idle(api)
    assert s["commanded_pose"] == pytest.approx(NEAR, abs=1e-6)
    assert s["k"] > body["k"]
    go_home(api)


@pytest.mark.parametrize("body", [
    {"type": "circle", "center": [0.40, 0.78], "radius": 0.02, "duration": 0.6, "turns": 1},
    {"type": "p2p", "waypoints": [list(HOME), [0.42, 0.79], [0.41, 0.80]], "duration": 0.4},
    {**line(), "shaper": "zv"},
], ids=["circle", "p2p", "line-zv"])
def test_other_trajectory_types_run(api, body):
    go_home(api)
    r = api.post("/api/trajectories", json=body)
    assert r.status_code == 200, r.text
    assert r.json()["trajectory"]["type"] == body["type"]
    wait_idle(api)
    go_home(api)


def test_running_trajectory_conflicts_unless_queued(api):
    go_home(api)
    r = api.post("/api/trajectories", json=line(duration=3.0))
    assert r.status_code == 200, r.text
    first_end_k = r.json()["end_k"]
    assert state(api)["mode"] == "running"
    before = snapshot(api)
    assert_error(api.post("/api/trajectories", json=line(end=HOME)), 409, "running")
    assert snapshot(api) == before
    # 422 takes precedence over 409 while running too
    assert_error(api.post("/api/trajectories", json=line(end=[0.40, 2.0])), 422)
    assert snapshot(api) == before
    r = api.post("/api/trajectories", json=line(end=HOME, queue=True))
    assert r.status_code == 200, r.text
    queued = r.json()
    assert queued["queued"] is True and queued["start_k"] >= first_end_k
    s = state(api)
    assert len(s["queue"]) == 1 and s["tail_pose"] == pytest.approx(HOME, abs=1e-6)
    s = wait_idle(api)
    assert s["commanded_pose"] == pytest.approx(HOME, abs=1e-6)


def test_start_away_from_the_commanded_pose_needs_approach(api):
    go_home(api)
    away = line(start=[0.42, 0.80])
    before = snapshot(api)
    error = assert_error(api.post("/api/trajectories", json=away), 409, "approach")
    assert error["kind"] == "conflict"
    assert snapshot(api) == before
    r = api.post("/api/trajectories", json={**away, "approach": True})
    assert r.status_code == 200, r.text
    assert r.json()["trajectory"]["approach"] is True
    s = wait_idle(api)
    assert s["commanded_pose"] == pytest.approx(NEAR, abs=1e-6)
    go_home(api)


def test_a_start_within_a_tenth_of_a_millimetre_is_the_commanded_pose(api):
    go_home(api)
    r = api.post("/api/trajectories", json=line(start=[HOME[0] + 5e-5, HOME[1]]))
    assert r.status_code == 200, r.text
    wait_idle(api)
    go_home(api)


def test_invalid_trajectory_takes_precedence_over_a_wrong_start(api):
    go_home(api)
    before = snapshot(api)
    body = line(start=[0.42, 0.80], end=[0.40, 2.0])
    error = assert_error(api.post("/api/trajectories", json=body), 422)
    assert error["kind"] == "rejected"
    assert snapshot(api) == before


INVALID_TRAJECTORIES = [
    # (body, words the message must contain)
    ({**line(), "duration": "fast"}, ["duration", "number"]),
    ({**line(), "duration": True}, ["duration"]),
    ({**line(), "end": [0.45]}, ["end", "[x, y]"]),
    ({**line(), "end": "0.45,0.78"}, ["end"]),
    ({**line(), "duration": 0}, ["duration", "greater than 0"]),
    ({**line(), "hold": -1}, ["hold"]),
    ({**line(), "speed": 3}, ["speed", "unknown field", "allowed", "duration"]),
    ({"type": "line", "duration": 0.2}, ["end", "required"]),
    ({**line(), "type": "spiral"}, ["spiral", "line", "circle", "p2p"]),
    ({k: v for k, v in line().items() if k != "type"}, ["type"]),
    ({**line(), "shaper": "zzz"}, ["shaper", "zv"]),
    ({**line(), "queue": "yes"}, ["queue"]),
    ({"type": "circle", "center": [0.40, 0.75], "radius": -0.05, "duration": 1.0}, ["radius"]),
    ({"type": "circle", "center": [0.40, 0.75], "radius": 0.05, "duration": 1.0, "end": [0, 0]},
     ["end", "unknown field", "radius"]),
    ({"type": "p2p", "waypoints": [list(HOME)], "duration": 1.0}, ["waypoints", "2"]),
    (line(end=[0.40, 2.0]), ["end-effector"]),  # unreachable: leaves the workspace
    (line(end=[1.5, 0.80], duration=2.0), ["stroke"]),
    (line(end=[0.45, 0.78], duration=0.05), ["velocity limit"]),
    (line(end=[0.41, 0.80], duration=0.03), ["acceleration limit"]),
    ([1, 2], ["type"]),
]


@pytest.mark.parametrize("body, words", INVALID_TRAJECTORIES,
                         ids=[f"{i}" for i in range(len(INVALID_TRAJECTORIES))])
def test_invalid_trajectory_is_422_and_changes_nothing(api, body, words):
    wait_idle(api)
    before = snapshot(api)
    assert_error(api.post("/api/trajectories", json=body), 422, *words)
    assert snapshot(api) == before


CLASS_NAME = re.compile(r"\b[A-Z][a-z]+(?:[A-Z][a-z]*)+\b")  # LineTrajectory, TrajectoryPlan


def test_a_line_to_where_the_rig_already_is_says_so_in_plain_words(api):
    """Issue 10: a line started twice said "LineTrajectory has zero length ..."."""
    go_home(api)
    assert api.post("/api/trajectories", json=line()).status_code == 200
    wait_idle(api)
    before = snapshot(api)
    messages = []
    for body in (line(), line(start=NEAR)):  # the start defaulted, or given as the rig's pose
        error = assert_error(api.post("/api/trajectories", json=body), 422,
                             "the rig is already at (0.45, 0.78) m",
                             "a line needs an end point different from its start")
        messages.append(error["message"])
    # ends that coincide elsewhere (checked before the start, 422 before 409)
    error = assert_error(api.post("/api/trajectories", json=line(start=HOME, end=HOME)), 422,
                         "a line needs an end point different from its start", "(0.4, 0.8) m")
    messages.append(error["message"])
    p2p = {"type": "p2p", "waypoints": [NEAR, [0.44, 0.78], [0.44, 0.78]], "duration": 0.4}
    error = assert_error(api.post("/api/trajectories", json=p2p), 422,
                         "waypoints 2 and 3", "same point (0.44, 0.78) m", "must differ")
    messages.append(error["message"])
    for message in messages:
        assert not CLASS_NAME.search(message), message
    assert snapshot(api) == before
    go_home(api)


@pytest.mark.parametrize("text", [
    '{"type": "line", "end": [NaN, 0.78], "duration": 0.2}',
    '{"type": "line", "end": [0.45, 0.78], "duration": Infinity}',
    '{"type": "line", "end": [0.45, 0.78], "duration": 1e999}',
], ids=["nan", "infinity", "overflow"])
def test_non_finite_numbers_are_rejected(api, text):
    wait_idle(api)
    before = snapshot(api)
    assert_error(post_raw(api, "/api/trajectories", text), 422, "finite")
    assert snapshot(api) == before


def test_malformed_or_missing_body_is_a_readable_422(api):
    assert_error(post_raw(api, "/api/trajectories", '{"type": "line",'), 422, "JSON")
    assert_error(api.post("/api/trajectories"), 422, "body")


def test_replies_carry_the_applied_sample_index_and_it_increases(api):
    go_home(api)
    ks = []
    requests = [("post", "/api/controller", {"enabled": False}),
                ("put", "/api/gains", {"K": 6.0}),
                ("put", "/api/estimator", {"sigma_m": 2.0}),
                ("post", "/api/stop", None),
                ("post", "/api/trajectories", line())]
    for method, path, body in requests:
        r = getattr(api, method)(path, json=body)
        assert r.status_code == 200, (path, r.text)
        k = r.json()["k"]
        assert isinstance(k, int), path
        ks.append(k)
        wait_for(lambda k=k: state(api)["k"] > k, "the loop to pass the applied sample")
    assert ks == sorted(ks) and len(set(ks)) == len(ks), ks
    wait_idle(api)
    go_home(api)


# ----------------------------------------------------------------------------- stop, home


def test_stop_ends_a_motion_early_at_rest(api):
    go_home(api)
    far = [0.50, 0.76]
    r = api.post("/api/trajectories", json=line(end=far, duration=3.0))
    assert r.status_code == 200, r.text
    start_k, end_k = r.json()["start_k"], r.json()["end_k"]
    third = start_k + (end_k - start_k) // 3
    wait_for(lambda: state(api)["k"] > third, "a third of the motion")
    r = api.post("/api/stop", json={"duration": 0.2})
    assert r.status_code == 200, r.text
    body = r.json()
    assert isinstance(body["k"], int) and body["stopping"] is True
    assert body["end_k"] < end_k
    s = wait_idle(api)
    assert math.dist(s["commanded_pose"], far) > 1e-3  # stopped on the way
    assert math.dist(s["commanded_pose"], HOME) > 0.01
    assert state(api)["tail_pose"] == pytest.approx(s["commanded_pose"], abs=1e-9)
    r = api.post("/api/stop")  # at rest: nothing to stop
    assert r.status_code == 200, r.text
    go_home(api)


@pytest.mark.parametrize("body, words", [
    ({"duration": -1}, ["duration"]),
    ({"duration": "soon"}, ["duration"]),
    ({"when": 1}, ["when", "unknown field", "duration"]),
])
def test_bad_stop_is_422(api, body, words):
    assert_error(api.post("/api/stop", json=body), 422, *words)


def test_home_returns_home_and_conflicts_while_running(api):
    go_home(api)
    r = api.post("/api/home")
    assert r.status_code == 200 and r.json()["already_home"] is True
    assert isinstance(r.json()["k"], int)
    r = api.post("/api/trajectories", json=line(duration=3.0))
    assert r.status_code == 200, r.text
    before = snapshot(api)
    assert_error(api.post("/api/home"), 409, "running")
    assert snapshot(api) == before
    wait_idle(api)
    r = api.post("/api/home")
    assert r.status_code == 200, r.text
    assert r.json()["already_home"] is False and isinstance(r.json()["k"], int)
    s = wait_idle(api)
    assert s["commanded_pose"] == pytest.approx(HOME, abs=1e-6)


# ----------------------------------------------------------------------------- gains, controller


GAIN_KEYS = {"P", "D", "K", "velocity_error_hz", "acceleration_hz", "gauge_hz",
             "return_frequency_hz"}


def test_gains_get_and_put_a_subset(api):
    gains = api.get("/api/gains").json()
    assert set(gains) >= GAIN_KEYS
    r = api.put("/api/gains", json={"P": 12.0, "gauge_hz": 0.1})
    assert r.status_code == 200, r.text
    assert isinstance(r.json()["k"], int)
    now = api.get("/api/gains").json()
    assert now["P"] == 12.0 and now["gauge_hz"] == 0.1
    assert {k: now[k] for k in GAIN_KEYS - {"P", "gauge_hz"}} == \
        {k: gains[k] for k in GAIN_KEYS - {"P", "gauge_hz"}}
    assert state(api)["gains"]["P"] == 12.0
    restore = {"P": gains["P"], "gauge_hz": gains["gauge_hz"]}
    assert api.put("/api/gains", json=restore).status_code == 200


@pytest.mark.parametrize("body, words", [
    ({"P": 25.0}, ["P", "20"]),
    ({"D": 1.0}, ["D", "5"]),
    ({"K": -1.0}, ["K", "0"]),
    ({"gauge_hz": 3.0}, ["gauge_hz", "2"]),
    ({"return_frequency_hz": 0.01}, ["return_frequency_hz", "0.05"]),
    ({"P": "high"}, ["P", "number"]),
    ({"P": 10.0, "Q": 1.0}, ["Q", "unknown field", "return_frequency_hz"]),
    ({}, ["at least one", "P"]),
])
def test_gains_out_of_bounds_are_422_and_change_nothing(api, body, words):
    before = snapshot(api)
    assert_error(api.put("/api/gains", json=body), 422, *words)
    assert snapshot(api) == before


def test_gain_not_finite_is_422(api):
    before = snapshot(api)
    assert_error(post_raw(api, "/api/gains", "{}"), 405)
    r = api.put("/api/gains", content=b'{"P": NaN}', headers={"content-type": "application/json"})
    assert_error(r, 422, "P", "finite")
    assert snapshot(api) == before


def test_gains_outside_the_box_need_allow_unstable_and_show_a_warning(api):
    """Issue 10: the paper's own D 20 self-excites here, so it lies outside the validated box;
    it stays reachable with an explicit opt-in, which is an event and a warning."""
    from estimator_core.tunables import box

    before = snapshot(api)
    bad = {"P": box("P")[1] + 5.0, "D": box("D")[1] + 5.0}
    error = assert_error(api.put("/api/gains", json=bad), 422, "allow_unstable", "box")
    assert {e["field"] for e in error["errors"]} == {"P", "D"}  # every bad field, not the first
    assert snapshot(api) == before
    assert state(api)["controller"]["warning"] is None
    r = api.put("/api/gains", json={**bad, "allow_unstable": True})
    assert r.status_code == 200, r.text
    assert r.json()["allow_unstable"] is True and "outside the validated box" in r.json()["warning"]
    c = state(api)["controller"]
    assert c["allow_unstable"] is True and c["warning"] == r.json()["warning"]
    client = api.app.state.runtime.client
    _wait_for(lambda: any(e.type == "unstable_gains" and e.payload.get("D") == bad["D"]
                         for e in client.events_since(0)[0]), "the unstable_gains event")
    # other gains can change meanwhile; P, D back inside the box clear the warning
    assert api.put("/api/gains", json={"K": 7.0}).json()["warning"] is not None
    restore = {k: before[1][k] for k in ("P", "D", "K")}
    r = api.put("/api/gains", json=restore)
    assert r.status_code == 200, r.text
    assert r.json()["warning"] is None and state(api)["controller"]["warning"] is None
    assert snapshot(api) == before


def test_a_gain_update_with_several_bad_fields_lists_each_with_what_is_allowed(api):
    from estimator_core.tunables import TUNABLES

    def allowed(name):  # what the message says is allowed, range and unit
        t = TUNABLES[name]
        return t.bounds.text(t.unit)

    before = snapshot(api)
    body = {"P": "high", "D": before[1]["D"], "K": TUNABLES["K"].bounds.upper + 1.0,
            "gauge_hz": TUNABLES["gauge_hz"].bounds.upper + 1.0,
            "return_frequency_hz": TUNABLES["return_frequency_hz"].bounds.lower / 2.0}
    error = assert_error(api.put("/api/gains", json=body), 422)
    by_field = {e["field"]: e["message"] for e in error["errors"]}
    assert set(by_field) == {"P", "K", "gauge_hz", "return_frequency_hz"}  # not the valid D
    assert "number" in by_field["P"] and allowed("P") in by_field["P"]
    for name in ("K", "gauge_hz", "return_frequency_hz"):
        assert allowed(name) in by_field[name], by_field[name]
    for field, message in by_field.items():
        assert f"{field}: {message}" in error["message"]  # the summary names every one too
        assert "Value error" not in message
    assert snapshot(api) == before


def test_controller_on_and_off(api):
    r = api.post("/api/controller", json={"enabled": True, "mode": "paper+damping"})
    assert r.status_code == 200, r.text
    assert isinstance(r.json()["k"], int)
    s = state(api)
    assert s["controller"]["enabled"] is True and s["controller"]["mode"] == "paper+damping"
    r = api.post("/api/controller", json={"enabled": False})
    assert r.status_code == 200, r.text
    assert state(api)["controller"]["enabled"] is False


@pytest.mark.parametrize("body, words", [
    ({"enabled": True, "mode": "turbo"}, ["mode", "paper+damping"]),
    ({"enabled": "yes"}, ["enabled", "bool"]),
    ({"mode": "paper"}, ["enabled", "required"]),
    ({"enabled": True, "gain": 3}, ["gain", "unknown field"]),
])
def test_bad_controller_request_is_422_and_changes_nothing(api, body, words):
    before = snapshot(api)
    assert_error(api.post("/api/controller", json=body), 422, *words)
    assert snapshot(api) == before


def test_clear_fault_without_a_fault(api):
    r = api.post("/api/fault/clear")
    assert r.status_code == 200, r.text
    assert r.json()["cleared"] is False and isinstance(r.json()["k"], int)
    assert state(api)["fault"] is False


# ----------------------------------------------------------------------------- estimator


def test_estimator_retune_and_reset(api):
    r = api.put("/api/estimator", json={"sigma_m": 2.5})
    assert r.status_code == 200, r.text
    assert isinstance(r.json()["k"], int)
    assert state(api)["estimator"]["tuning"]["sigma_m"] == 2.5
    assert api.put("/api/estimator", json={"sigma_m": 2.0}).status_code == 200
    r = api.post("/api/estimator/reset")
    assert r.status_code == 200, r.text
    assert isinstance(r.json()["k"], int)


@pytest.mark.parametrize("body, words", [
    ({"sigma_m": -1.0}, ["sigma_m", "[0.001, 1000] m/s^2", "got -1.0"]),
    ({"q_offset": 2.0}, ["q_offset", "[1e-14, 1] (1/m)^2/s"]),
    ({"q_offset": "x"}, ["q_offset"]),
    ({"alpha": 1.0}, ["alpha", "unknown field", "sigma_kappa"]),
    ({}, ["at least one"]),
])
def test_bad_estimator_tuning_is_422_and_changes_nothing(api, body, words):
    before = snapshot(api)
    assert_error(api.put("/api/estimator", json=body), 422, *words)
    assert snapshot(api) == before


# ----------------------------------------------------------------------------- faults (issue 13)


def _faults(api) -> dict:
    r = api.get("/api/faults")
    assert r.status_code == 200, r.text
    return r.json()


def test_a_fault_injected_through_the_api_is_detected_and_cleared(api):
    """POST /api/faults (the fields of simulate --fault) -> its sample; the stuck gauge is
    detected and the state and GET /api/faults say so; DELETE removes it."""
    assert api.delete("/api/faults").status_code == 200
    before = state(api)["estimator"]["health"]["detections"]["gauge_stuck"]
    t0 = state(api)["t"] + 0.05
    r = api.post("/api/faults", json={"kind": "gauge-stuck", "target": "gauge2", "t0": t0,
                                      "duration": 0.2})
    assert r.status_code == 200, r.text
    body = r.json()
    (fault,) = body["faults"]
    assert body["source"] == "emulated" and body["k"] <= fault["sample"]
    assert fault["sample"] == math.ceil(t0 * SAMPLE_RATE_HZ - 1e-9)
    assert fault["end_sample"] == fault["sample"] + 800
    wait_for(lambda: state(api)["estimator"]["health"]["detections"]["gauge_stuck"] > before,
             "the stuck gauge to be detected")
    listed = _faults(api)
    assert listed["faults"] == [fault] and "gauge_stuck" in listed["health"]["detections"]
    assert state(api)["faults"] == [fault]
    r = api.delete("/api/faults")
    assert r.status_code == 200 and r.json()["removed"] == 1, r.text
    assert _faults(api)["faults"] == []


@pytest.mark.parametrize("body, words", [
    ({"kind": "gauge-drift", "target": "gauge2"}, ["kind"]),
    ({"kind": "gauge-offset", "target": "drive1", "param": 3}, ["gauge1, gauge2, gauge3"]),
    ({"kind": "gauge-nan", "target": "gauge2", "duration": 1, "param": 3}, ["takes no PARAM"]),
    ({"kind": "gauge-nan", "target": "gauge2", "t0": 0.0, "duration": 1}, ["not in the future"]),
    ({"kind": "gauge-nan", "target": "gauge2", "duration": -1}, ["duration"]),
    ({"kind": "gauge-nan", "target": "gauge2", "when": 1}, ["when"]),
])
def test_a_bad_fault_is_422_and_changes_nothing(api, body, words):
    api.delete("/api/faults")
    before = snapshot(api)
    assert_error(api.post("/api/faults", json=body), 422, *words)
    assert snapshot(api) == before
    assert _faults(api)["faults"] == []


def test_the_estimator_reset_reinitialises_and_latches_the_controller_off(api):
    """POST /api/estimator/reset re-initialises from the actuator filters (valid in motion);
    the controller is switched off while the estimate re-converges and may be switched on
    again (which acknowledges the latch)."""
    wait_idle(api)
    r = api.post("/api/controller", json={"enabled": True, "mode": "paper+damping"})
    assert r.status_code == 200, r.text
    try:
        r = api.post("/api/estimator/reset")
        assert r.status_code == 200 and r.json()["how"] == "reinitialised", r.text
        s = wait_for(lambda: (lambda s: s if not s["controller"]["enabled"] else None)(
            state(api)), "the controller to be switched off")
        assert s["estimator"]["health"]["latched"]
        r = api.post("/api/controller", json={"enabled": True})
        assert r.status_code == 200, r.text
        assert not state(api)["estimator"]["health"]["latched"]
    finally:
        api.post("/api/controller", json={"enabled": False, "mode": "paper+damping"})


# ----------------------------------------------------------------------------- token


@pytest.fixture(scope="module")
def remote(api):
    """An app as bound to all interfaces (not actually bound: TestClient does not listen),
    sharing the module's loop process."""
    settings = Settings(host="0.0.0.0", port=8000, viser_port=0, token=TOKEN)
    loop = api.app.state.runtime.process
    with TestClient(create_app(settings, loop=loop)) as client:
        yield client


def test_token_required_for_changes_when_not_local(api, remote):
    assert remote.get("/api/config").json()["token_required"] is True
    assert remote.get("/api/state").status_code == 200  # reading stays open
    assert remote.get("/api/gains").status_code == 200
    before = snapshot(api)
    for headers in ({}, {"Authorization": "Bearer wrong-token-000"},
                    {"Authorization": f"Basic {TOKEN}"}):
        r = remote.post("/api/controller", json={"enabled": False}, headers=headers)
        assert_error(r, 401, "token")
        assert r.headers["www-authenticate"] == "Bearer"
        assert_error(remote.put("/api/gains", json={"P": 9.0}, headers=headers), 401)
        assert_error(remote.post("/api/trajectories", json=line(), headers=headers), 401)
    bad = {"type": "line", "end": "nowhere"}  # the token is checked before the body
    assert_error(remote.post("/api/trajectories", json=bad), 401, "token")
    assert snapshot(api) == before
    r = remote.post("/api/controller", json={"enabled": False},
                    headers={"Authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 200, r.text


def test_local_app_needs_no_token(api):
    assert api.post("/api/controller", json={"enabled": False}).status_code == 200


def test_telemetry_websocket_is_routed_before_the_dashboard(api, remote):
    with api.websocket_connect("/ws/telemetry") as ws:
        hello = ws.receive_json()
    assert hello["type"] == "hello"
    with remote.websocket_connect(f"/ws/telemetry?token={TOKEN}") as ws:
        assert ws.receive_json()["type"] == "hello"


# ----------------------------------------------------------------------------- dashboard


def test_dashboard_not_built_page(tmp_path):
    client = TestClient(create_app(Settings(viser_port=0), web_dir=tmp_path))  # no lifespan
    r = client.get("/")
    assert r.status_code == 200 and "not built" in r.text
    assert_error(client.get("/api/state"), 503, "not running")


def test_dashboard_served_after_the_api(tmp_path):
    (tmp_path / "index.html").write_text("<html>flexrig dashboard</html>")
    (tmp_path / "app.js").write_text("console.log(1)")
    client = TestClient(create_app(Settings(viser_port=0), web_dir=tmp_path))
    assert "flexrig dashboard" in client.get("/").text
    assert client.get("/app.js").text == "console.log(1)"
    assert client.get("/docs").status_code == 200
    assert_error(client.get("/api/config/x"), 404)
    assert client.get("/api/config").json()["channels"] == list(TELEMETRY_CHANNELS)


# ----------------------------------------------------------------------------- settings, serve


def test_settings_from_env_and_flags():
    env = {"FLEXRIG_HOST": "127.0.0.2", "FLEXRIG_PORT": "9000", "FLEXRIG_VISER_PORT": "0",
           "FLEXRIG_SPEED": "2", "FLEXRIG_TOKEN": ""}
    s = Settings.load(env, {"port": "9100", "seed": "3"})
    assert (s.host, s.port, s.viser_port, s.speed, s.seed) == ("127.0.0.2", 9100, 0, 2.0, 3)
    assert s.token is None and not s.token_required and not s.viser_enabled
    assert "token" not in repr(Settings(token=TOKEN)).replace("token_generated", "")
    remote = Settings(host="0.0.0.0")
    assert remote.token_required and remote.token_generated and len(remote.token) >= 16
    assert Settings(host="0.0.0.0").token != remote.token
    with pytest.raises(dataclasses.FrozenInstanceError):
        remote.port = 1


@pytest.mark.parametrize("env, flags, words", [
    ({"FLEXRIG_PORT": "http"}, {}, ["FLEXRIG_PORT", "1..65535"]),
    ({}, {"port": "70000"}, ["--port", "1..65535"]),
    ({}, {"viser_port": "-1"}, ["--viser-port", "0 to disable"]),
    ({"FLEXRIG_SPEED": "inf"}, {}, ["FLEXRIG_SPEED", "[0.01, 100]"]),
    ({}, {"speed": "0"}, ["--speed"]),
    ({}, {"token": "short"}, ["--token", "8"]),
    ({}, {"seed": "-2"}, ["--seed", ">= 0"]),
    ({}, {"host": "a b"}, ["--host"]),
    ({"FLEXRIG_VISER_PORT": "8000"}, {}, ["FLEXRIG_VISER_PORT", "HTTP port"]),
])
def test_bad_settings_name_their_source(env, flags, words):
    with pytest.raises(SettingsError) as info:
        Settings.load(env, flags)
    for word in words:
        assert word in str(info.value)


def listening_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    sock.listen(1)
    return sock


@pytest.mark.parametrize("option", ["--port", "--viser-port"])
def test_serve_refuses_a_busy_port_before_starting(capsys, monkeypatch, option):
    import server.serve

    def must_not_run(*args, **kwargs):
        raise AssertionError("the server started despite a busy port")

    monkeypatch.setattr(server.serve, "run", must_not_run)
    with listening_socket() as busy:
        port = busy.getsockname()[1]
        other = "--viser-port" if option == "--port" else "--port"
        with listening_socket() as probe:
            free = probe.getsockname()[1]  # released below, so free for the other option
        code = main(["serve", option, str(port), other, str(free)])
    captured = capsys.readouterr()
    assert code == 2
    assert captured.out == ""
    assert "in use" in captured.err and str(port) in captured.err


def test_serve_prints_a_generated_token_when_not_local(capsys, monkeypatch):
    import server.serve

    seen = {}

    def fake_bind(host, port, option):  # never bind all interfaces in a test
        seen["bound"] = (host, port)
        return socket.socket()

    def fake_run(settings, http_socket, *, out):
        http_socket.close()
        seen["settings"] = settings
        return 0

    monkeypatch.setattr(server.serve, "bind_socket", fake_bind)
    monkeypatch.setattr(server.serve, "run", fake_run)
    monkeypatch.setenv("FLEXRIG_HOST", "0.0.0.0")
    assert main(["serve", "--viser-port", "0"]) == 0
    out = capsys.readouterr().out
    settings = seen["settings"]
    assert seen["bound"] == ("0.0.0.0", 8000)
    assert settings.token_generated and settings.token in out


# ----------------------------------------------------------------------------- stale loop

def test_a_circle_starts_where_the_rig_is_when_that_lies_on_it(api):
    """A circle's first point defaults to the commanded pose: the circle starts at the angle
    of the pose seen from its center; a pose off the circle is 409 unless approach."""
    go_home(api)
    on_circle = {"type": "circle", "center": [HOME[0] + 0.02, HOME[1]], "radius": 0.02,
                 "duration": 1.5}
    r = api.post("/api/trajectories", json=on_circle)
    assert r.status_code == 200, r.text
    assert r.json()["trajectory"]["start"] == pytest.approx(list(HOME), abs=1e-12)
    wait_idle(api)
    assert state(api)["commanded_pose"] == pytest.approx(list(HOME), abs=1e-9)
    off_circle = {**on_circle, "radius": 0.03}
    assert_error(api.post("/api/trajectories", json=off_circle), 409, "approach")
    r = api.post("/api/trajectories", json={**off_circle, "approach": True})
    assert r.status_code == 200, r.text
    assert r.json()["trajectory"]["approach"] is True
    wait_idle(api)
    go_home(api)


def test_health_503_while_the_loop_stalls(api):
    pid = api.get("/api/state").json()["loop"]["pid"]
    os.kill(pid, signal.SIGSTOP)
    try:
        r = wait_for(lambda: (h := api.get("/api/health")).status_code == 503 and h,
                     "the heartbeat to go stale")
        error = assert_error(r, 503, "heartbeat")
        assert error["kind"] == "unavailable"
        assert r.json()["ok"] is False and r.json()["heartbeat_age_s"] > 0.1
    finally:
        os.kill(pid, signal.SIGCONT)
    wait_for(lambda: api.get("/api/health").status_code == 200, "the loop to recover")


def test_zz_health_503_and_clear_errors_once_the_loop_is_stopped(api):
    """Last test of the module: it stops the module's loop process."""
    api.app.state.runtime.process.stop()
    r = api.get("/api/health")
    assert_error(r, 503, "not running")
    assert r.json()["loop_state"] == "stopped"
    assert_error(api.get("/api/state"), 503, "not running")
    assert_error(api.post("/api/trajectories", json=line()), 503, "not running")
    body = json.loads(api.get("/api/health").text)
    assert body["heartbeat_age_s"] is None or math.isfinite(body["heartbeat_age_s"])
