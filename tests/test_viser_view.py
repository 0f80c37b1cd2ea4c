"""server.viser_view: a real viser server on a free port, fed by a fake loop client that serves
rows from a small in-memory TelemetryRing.

What is checked: the scene nodes exist and are updated with the kernel's link shapes, both on
the server's handles and on the wire as a websocket client receives it (viser's wire format:
16-byte header, zstd msgpack, 8-byte aligned binary buffers); GUI changes sent by that client
(deformation exaggeration, show truth) take effect; non-finite poses hide their links; trails
stay bounded; a busy port raises the clear error (both before viser starts and when viser
moved to another port); the view stops cleanly; the automatic deflection exaggeration (the
pure rule with its hysteresis, and in the view: automatic until a user sets it, automatic again
once the Auto box is ticked); the camera frames the whole mechanism; viser's panel is folded
and its software-WebGL notice removed. No timed assertions: waits poll with generous timeouts.
"""

from __future__ import annotations

import math
import socket
import threading

import msgspec
import numpy as np
import pytest
import viser
import zstandard
from _support import wait_for as _wait_for

from estimator_core.estimation.dae_ukf import DaeUkfParameters
from estimator_core.estimation.estimator import EstimatorParameters
from estimator_core.model.link_shape import link_sampling, long_link_points, short_link_points
from estimator_core.model.modes import modal_basis
from rig_emulator.loop.closedloop import ClosedLoopConfig
from rig_emulator.plant.emulator import EmulatorConfig
from server import viser_view
from server.ports import bind_socket
from server.settings import SettingsError
from server.telemetry import CHANNEL_INDEX as CI
from server.telemetry import TELEMETRY_CHANNELS, TelemetryRing
from server.viser_view import (
    AUTO_BAND,
    AUTO_TARGET,
    EXAGGERATION_RANGE,
    NODE_NAMES,
    PortUnavailableError,
    ViserView,
    auto_exaggeration,
    camera_framing,
    check_port_free,
)

HOST = "127.0.0.1"
N_TRUE, N_EST = 3, 2
CONFIG = ClosedLoopConfig(
    emulator=EmulatorConfig(n_modes=N_TRUE, family="clamped"),
    estimator=EstimatorParameters(dae=DaeUkfParameters(n_modes=N_EST, family="pinned")))
EST_LINK = "/flexrig/est/long_link"
TRUE_LINK = "/flexrig/truth/long_link"


@pytest.fixture(scope="module")
def bases():
    emu, dae = CONFIG.emulator, CONFIG.estimator.dae
    return {"true": modal_basis(emu.truth_rig, emu.family, emu.n_modes),
            "est": modal_basis(emu.rig, dae.family, dae.n_modes)}


class FakeClient:
    """The part of LoopClient the view uses."""

    def __init__(self, ring: TelemetryRing):
        self.ring = ring
        self.writer = ring.writer()
        self.readers = []

    def reader(self, start="now", max_lag_s=1.0):
        r = self.ring.reader(start=start, max_lag_s=max_lag_s)
        self.readers.append(r)
        return r

    def write(self, n: int, pose: dict) -> int:
        """Append n rows holding one pose; returns the write count."""
        k0 = self.writer.count
        rows = np.full((n, len(TELEMETRY_CHANNELS)), np.nan)
        rows[:, CI["k"]] = np.arange(k0, k0 + n)
        for name, value in pose.items():
            rows[:, CI[name]] = value
        return self.writer.append(rows)


def pose(a1=1.2, a2=2.0, s1=0.02, s2=-0.03, qe_est=(0.01, -0.004), qe_true=(0.012, -0.003, 0.001),
         ee=(0.42, 0.79)):
    p = {"alpha1_est": a1, "alpha2_est": a2, "s1_est": s1, "s2_est": s2,
         "alpha1_true": a1 + 1e-3, "alpha2_true": a2, "s1_true": s1, "s2_true": s2}
    for i, v in enumerate(qe_est, start=1):
        p[f"qe_est_{i}"] = v
    for i, v in enumerate(qe_true, start=1):
        p[f"qe_true_{i}"] = v
    for j, m in enumerate(("ee_des", "ee_est", "ee_true")):
        p[f"{m}_x"], p[f"{m}_y"] = ee[0] + 1e-3 * j, ee[1]
    return p


def expected_segments(basis, p, tag, exaggeration=1.0):
    smp = link_sampling(basis, 101)
    n = smp.n_modes
    q = np.array([p[f"alpha1_{tag}"], p[f"alpha2_{tag}"],
                  *(p[f"qe_{tag}_{i}"] for i in range(1, n + 1))])
    s = np.array([p[f"s1_{tag}"], p[f"s2_{tag}"]])
    pts = long_link_points(smp, q, s, exaggeration)
    segs = np.zeros((pts.shape[0] - 1, 2, 3), dtype=np.float32)
    segs[:, 0, :2], segs[:, 1, :2] = pts[:-1], pts[1:]
    return segs, short_link_points(smp, q, s)


def free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]



def wait_for(predicate, timeout: float = 30.0, what: str = "condition"):
    return _wait_for(predicate, what, timeout)


def wait_drawn(view, count_before):
    """Wait until the view has drawn a row written after ``count_before``."""
    wait_for(lambda: (view.stats()["last_k"] or -1) >= count_before, what="the view to draw")


@pytest.fixture
def make_view(ring, bases):
    views = []

    def make(**kw):
        kw.setdefault("host", HOST)
        kw.setdefault("port", free_port())
        v = ViserView(FakeClient(ring), CONFIG, truth_basis=bases["true"],
                      estimator_basis=bases["est"], **kw)
        views.append(v)
        return v

    yield make
    for v in views:
        v.stop()


# ------------------------------------------------------------------------- a websocket client


class WireClient:
    """Minimal viser client: connects with viser's subprotocol and decodes what it receives."""

    def __init__(self, port: int):
        from websockets.sync.client import connect

        self.ws = connect(f"ws://{HOST}:{port}",
                          subprotocols=[f"viser-v{viser.__version__}"], max_size=None)
        self.messages: list[dict] = []
        self.lock = threading.Lock()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        dz = zstandard.ZstdDecompressor()
        try:
            while True:
                raw = self.ws.recv()
                n_inner = int.from_bytes(raw[0:8], "little")
                n_comp = int.from_bytes(raw[8:16], "little")
                inner = msgspec.msgpack.decode(dz.decompress(raw[16:16 + n_comp],
                                                             max_output_size=n_inner))
                bufs, off = [], 16 + n_comp
                for length in inner["binaryBufferLengths"]:
                    off += (8 - off % 8) % 8
                    bufs.append(raw[off:off + length])
                    off += length
                msgs = [self._resolve(m, bufs) for m in inner["messages"]]
                with self.lock:
                    self.messages.extend(msgs)
        except Exception:  # noqa: BLE001 - connection closed
            return

    def _resolve(self, obj, bufs):
        if isinstance(obj, dict):
            if "__binary_index" in obj and "dtype" in obj:
                return np.frombuffer(bufs[obj["__binary_index"]], dtype=np.dtype(obj["dtype"]))
            return {k: self._resolve(v, bufs) for k, v in obj.items()}
        if isinstance(obj, list):
            return [self._resolve(v, bufs) for v in obj]
        return obj

    def snapshot(self) -> list[dict]:
        with self.lock:
            return list(self.messages)

    def find(self, type_, name=None, **match):
        out = []
        for m in self.snapshot():
            if m.get("type") != type_ or (name is not None and m.get("name") != name):
                continue
            if all(m.get(k) == v for k, v in match.items()):
                out.append(m)
        return out

    def points_updates(self, name):
        return [m["updates"]["points"].reshape(-1, 2, 3)
                for m in self.find("SceneNodeUpdateMessage", name) if "points" in m["updates"]]

    def send(self, message: dict):
        self.ws.send(msgspec.msgpack.encode(message))

    def send_camera(self):
        """What a browser sends first: viser counts a client as connected (and runs its
        on_client_connect callbacks) from its first camera message."""
        self.send({"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0),
                   "position": (0.1, 0.4, 0.7), "fov": math.radians(75.0), "near": 0.01,
                   "far": 100.0, "image_height": 300, "image_width": 600,
                   "look_at": (0.1, 0.4, 0.0), "up_direction": (0.0, 1.0, 0.0)})

    def close(self):
        self.ws.close()
        self.thread.join(5.0)


# ------------------------------------------------------------------------------- tests


def test_scene_nodes_exist_and_follow_the_telemetry(make_view, bases):
    view = make_view(trail_s=1.0, exaggeration=1.0)  # set by hand: true scale
    view.start()
    assert view.running and view.port == view.requested_port
    assert view.url == f"http://{HOST}:{view.port}"
    assert set(NODE_NAMES) <= set(view.handles)
    client = view._client
    assert client.readers, "the view reads through client.reader()"

    p1 = pose()
    c1 = client.write(400, p1)
    wait_drawn(view, c1 - 8)
    h = view.handles
    seg_est, short_est = expected_segments(bases["est"], p1, "est")
    seg_true, _ = expected_segments(bases["true"], p1, "true")
    np.testing.assert_allclose(h[EST_LINK].points, seg_est, atol=1e-6)
    np.testing.assert_allclose(h[TRUE_LINK].points, seg_true, atol=1e-6)
    np.testing.assert_allclose(h["/flexrig/est/short_link"].points[0, :, :2], short_est,
                               atol=1e-6)
    np.testing.assert_allclose(h["/flexrig/est/sled_1"].position,
                               (CONFIG.emulator.rig.x_10 + p1["s1_est"], 0, 0), atol=1e-12)
    np.testing.assert_allclose(h["/flexrig/est/sled_2"].position,
                               (CONFIG.emulator.rig.x_20 + p1["s2_est"], 0, 0), atol=1e-12)
    np.testing.assert_allclose(h["/flexrig/est/joint"].position[:2], short_est[1], atol=1e-12)
    np.testing.assert_allclose(h["/flexrig/markers/ee_des"].position, (0.42, 0.79, 0.0))
    np.testing.assert_allclose(h["/flexrig/markers/ee_est"].position, (0.421, 0.79, 0.0))
    np.testing.assert_allclose(h["/flexrig/truth/ee_true"].position, (0.422, 0.79, 0.0))
    for name in (EST_LINK, TRUE_LINK, "/flexrig/markers/ee_des", "/flexrig/truth/ee_true"):
        assert h[name].visible, name

    p2 = pose(a1=1.0, a2=2.3, s1=-0.05, qe_est=(-0.02, 0.0))
    c2 = client.write(400, p2)
    wait_drawn(view, c2 - 8)
    seg2, _ = expected_segments(bases["est"], p2, "est")
    assert not np.allclose(seg2, seg_est, atol=1e-3)  # the pose really changed
    np.testing.assert_allclose(h[EST_LINK].points, seg2, atol=1e-6)

    st = view.stats()
    assert st["updates"] >= 2 and st["errors"] == 0, st["last_error"]
    assert st["rows_read"] > 0 and st["truth_modes"] == N_TRUE and st["estimator_modes"] == N_EST
    for key in ("rate_hz", "update_ms_mean", "update_ms_p95", "update_ms_max"):
        assert st[key] is not None and st[key] > 0, key


def test_a_websocket_client_receives_the_scene_and_drives_the_gui(make_view, bases):
    view = make_view(exaggeration=1.0)
    view.start()
    client = view._client
    p = pose()
    wait_drawn(view, client.write(200, p) - 8)  # drawn before the browser connects

    import urllib.request

    page = urllib.request.urlopen(view.url + "/", timeout=10).read()  # usable on its own
    assert b"<html" in page.lower()

    wire = WireClient(view.port)
    try:
        # the replay holds every node, already in its current state
        for name in NODE_NAMES:
            wait_for(lambda n=name: any(m.get("name") == n for m in wire.snapshot()),
                     what=f"node {name} on the wire")
        created = wire.find("LineSegmentsMessage", EST_LINK)
        assert created
        seg, _ = expected_segments(bases["est"], p, "est")
        state = [created[-1]["props"]["points"].reshape(-1, 2, 3), *wire.points_updates(EST_LINK)]
        np.testing.assert_allclose(state[-1], seg, atol=1e-6)

        # a new pose arrives as an update
        p2 = pose(a1=1.05, qe_est=(0.03, 0.01))
        client.write(200, p2)
        seg2, _ = expected_segments(bases["est"], p2, "est")
        wait_for(lambda: any(np.allclose(u, seg2, atol=1e-6)
                             for u in wire.points_updates(EST_LINK)),
                 what="the new long-link shape on the wire")

        # the GUI: the client moves the exaggeration slider to 10
        slider = wait_for(lambda: [m for m in wire.find("GuiSliderMessage")
                                   if m["props"]["label"].startswith("Deformation")],
                          what="the exaggeration slider")[-1]
        wire.send({"type": "GuiUpdateMessage", "uuid": slider["uuid"],
                   "updates": {"value": 10.0}})
        wait_for(lambda: view.stats()["exaggeration"] == 10.0, what="the slider value")
        seg10, _ = expected_segments(bases["est"], p2, "est", exaggeration=10.0)
        # redrawn even without new telemetry rows
        wait_for(lambda: any(np.allclose(u, seg10, atol=1e-5)
                             for u in wire.points_updates(EST_LINK)),
                 what="the exaggerated shape on the wire")
        np.testing.assert_allclose(view.handles[EST_LINK].points, seg10, atol=1e-5)

        # ... and hides the truth
        box = [m for m in wire.find("GuiCheckboxMessage")
               if m["props"]["label"] == "Show truth"][-1]
        wire.send({"type": "GuiUpdateMessage", "uuid": box["uuid"], "updates": {"value": False}})
        wait_for(lambda: wire.find("SetSceneNodeVisibilityMessage", "/flexrig/truth",
                                   visible=False), what="the truth hidden")
        assert not view.handles["/flexrig/truth"].visible
        assert view.stats()["show_truth"] is False
    finally:
        wire.close()
    assert view.stats()["errors"] == 0, view.stats()["last_error"]


def test_non_finite_pose_hides_the_links(make_view):
    view = make_view()
    view.start()
    client = view._client
    bad = pose()
    bad["alpha1_est"] = np.nan
    del bad["ee_true_x"]  # stays NaN
    wait_drawn(view, client.write(80, bad) - 8)
    h = view.handles
    assert not h[EST_LINK].visible and not h["/flexrig/est/short_link"].visible
    assert h[TRUE_LINK].visible  # the truth is finite
    assert not h["/flexrig/truth/ee_true"].visible
    st = view.stats()
    assert st["missing_est"] >= 1 and st["missing_true"] == 0 and st["errors"] == 0
    wait_drawn(view, client.write(80, pose()) - 8)
    assert h[EST_LINK].visible and h["/flexrig/truth/ee_true"].visible


def test_trails_are_bounded(make_view):
    view = make_view(trail_s=0.1, trail_hz=100.0)  # 10 points, one every 40 samples
    view.start()
    client = view._client
    cap = view.stats()["trail_capacity"]
    assert cap == 10
    for i in range(10):
        c = client.write(400, pose(ee=(0.40 + 0.001 * i, 0.80)))
        wait_drawn(view, c - 8)
    st = view.stats()
    assert st["trail_points"] == {"ee_des": cap, "ee_est": cap, "ee_true": cap}
    trail = view.handles["/flexrig/trails/ee_des"]
    assert trail.visible
    assert trail.points.shape[0] == cap  # cap points + the marker = cap segments
    view.set_show_trails(False)
    wait_for(lambda: not trail.visible, what="trails hidden")


def test_busy_port_is_a_clear_error(make_view):
    with socket.socket() as blocker:
        blocker.bind((HOST, 0))
        blocker.listen(1)
        port = blocker.getsockname()[1]
        view = make_view(port=port)
        with pytest.raises(PortUnavailableError) as err:
            view.start()
        assert str(err.value) == (f"viser port {port} on {HOST} is in use; choose another "
                                  f"with --viser-port (another flexrig serve?)")
        assert view.server is None and not view.running and view.port is None


def test_viser_moving_to_another_port_is_caught(make_view, monkeypatch):
    monkeypatch.setattr(viser_view, "check_port_free", lambda *a, **k: None)  # skip the pre-check
    with socket.socket() as blocker:
        blocker.bind((HOST, 0))
        blocker.listen(1)
        port = blocker.getsockname()[1]
        view = make_view(port=port)
        with pytest.raises(PortUnavailableError, match=f"viser port {port} on {HOST} is in use; "
                                                       "choose another with --viser-port") as err:
            view.start()
    assert err.value.got_port is not None and err.value.got_port != port
    assert view.server is None and not view.running
    check_port_free(HOST, err.value.got_port)  # the stray viser server was stopped


def test_check_port_free(monkeypatch):
    port = free_port()
    check_port_free(HOST, port)  # free: no error
    with socket.socket() as blocker:
        blocker.bind((HOST, port))
        blocker.listen(1)
        with pytest.raises(PortUnavailableError, match="HTTP port .* is in use; choose another "
                                                       "with --port"):
            check_port_free(HOST, port, what="HTTP port", option="--port")
        with pytest.raises(PortUnavailableError, match="HTTP port .* is in use; choose another "
                                                       "with --port") as err:
            bind_socket(HOST, port, "--port")  # the HTTP port's check: the same error
        assert isinstance(err.value, SettingsError) and isinstance(err.value, OSError)
    with pytest.raises(PortUnavailableError, match="--host 'no-such-host.invalid': cannot "
                                                   "resolve it"):
        check_port_free("no-such-host.invalid", port)


def test_view_stops_cleanly(make_view):
    view = make_view()
    view.start()
    thread = view._thread
    wait_drawn(view, view._client.write(80, pose()) - 8)
    port = view.port
    view.stop()
    assert not thread.is_alive() and not view.running and view.server is None
    assert view.stats()["running"] is False
    check_port_free(HOST, port)  # viser released its port
    view.stop()  # idempotent
    with pytest.raises(RuntimeError, match="create a new one"):
        view.start()
    names = {t.name for t in threading.enumerate()}
    assert "flexrig-viser-view" not in names


def test_bad_arguments_are_rejected(ring, bases):
    kw = dict(truth_basis=bases["true"], estimator_basis=bases["est"])
    c = FakeClient(ring)
    for bad, match in ((dict(port=70000), "port must be"), (dict(port=True), "port must be"),
                       (dict(rate_hz=0.5), "rate_hz must be"),
                       (dict(rate_hz=float("nan")), "rate_hz must be"),
                       (dict(trail_s=-1), "trail_s must be"),
                       (dict(exaggeration=1000), "exaggeration must be"),
                       (dict(host=""), "host must be")):
        args = dict(host=HOST, port=8080) | bad
        with pytest.raises(ValueError, match=match):
            ViserView(c, CONFIG, **args, **kw)
    with pytest.raises(TypeError, match="reader"):
        ViserView(object(), CONFIG, host=HOST, port=8080, **kw)
    view = ViserView(c, CONFIG, host=HOST, port=8080, **kw)  # not started: no server
    with pytest.raises(ValueError, match=r"exaggeration must be a number in \[1, 100\]"):
        view.set_exaggeration(0.5)
    assert view.stats()["running"] is False and view.port is None


# ------------------------------------------------------------------------------- auto exaggeration

LINK = 1.0  # m, the link length of the rule's tests


def test_auto_exaggeration_draws_the_largest_deflection_as_a_tenth_of_the_link():
    assert auto_exaggeration(None, 0.007, LINK) == 14.0  # 0.1 / 0.007 = 14.29: two digits
    assert auto_exaggeration(None, 0.0625, LINK) == 1.6
    assert auto_exaggeration(None, 0.0035, 0.5) == 14.0  # relative to the link's length
    for w in np.geomspace(1e-3, 1e-1, 41):  # the unclamped range: drawn at 10 % +- rounding
        g = auto_exaggeration(None, w, LINK)
        assert abs(g * w / LINK - AUTO_TARGET) <= 0.05 * AUTO_TARGET + 1e-12, (w, g)


def test_auto_exaggeration_is_clamped_to_1_100():
    lo, hi = EXAGGERATION_RANGE
    assert (lo, hi) == (1.0, 100.0)
    assert auto_exaggeration(None, 0.5, LINK) == lo  # a deflection of half the link: true scale
    assert auto_exaggeration(None, 1e-6, LINK) == hi
    assert auto_exaggeration(None, 0.0, LINK) == hi  # nothing to see: as large as allowed
    for g0 in (None, 1.0, 7.0, 100.0):
        for w in (0.0, 1e-9, 1e-4, 0.01, 0.3, 3.0):
            assert lo <= auto_exaggeration(g0, w, LINK) <= hi
    assert auto_exaggeration(100.0, 1e-7, LINK) == hi  # at a limit it stays there
    assert auto_exaggeration(1.0, 0.9, LINK) == lo


def test_auto_exaggeration_has_hysteresis():
    g = auto_exaggeration(None, 0.007, LINK)
    # while the drawn deflection stays within 5 %..20 % of the link the factor stays
    lo_edge, hi_edge = AUTO_BAND[0] * LINK / g, AUTO_BAND[1] * LINK / g
    for w in (0.004, lo_edge, 0.0055, 0.009, 0.012, hi_edge, 0.0071):
        assert auto_exaggeration(g, w, LINK) == g, w
    # beyond the band: a fresh choice, smaller for a growing deflection, larger for a fading one
    up = auto_exaggeration(g, 1.01 * hi_edge, LINK)
    down = auto_exaggeration(g, 0.99 * lo_edge, LINK)
    assert up == auto_exaggeration(None, 1.01 * hi_edge, LINK) < g
    assert down == auto_exaggeration(None, 0.99 * lo_edge, LINK) > g
    # no flicker: a deflection wobbling +-3 % about the switching point switches once
    drawn, cur = [], g
    for i in range(40):
        cur = auto_exaggeration(cur, hi_edge * (1 + 0.03 * (-1) ** i), LINK)
        drawn.append(cur)
    assert drawn[0] < g and set(drawn) == {drawn[0]}
    # a fresh choice lies inside the band, so choosing again keeps it
    for w in np.geomspace(1e-4, 1.0, 61):
        g1 = auto_exaggeration(None, w, LINK)
        assert auto_exaggeration(g1, w, LINK) == g1, w


def test_auto_exaggeration_without_a_deflection_and_bad_arguments():
    assert auto_exaggeration(14.0, math.nan, LINK) == 14.0  # no finite pose: keep the factor
    assert auto_exaggeration(None, math.inf, LINK) == 1.0
    assert auto_exaggeration(14.0, -1.0, LINK) == 14.0
    assert auto_exaggeration(500.0, 0.007, LINK) == 14.0  # a current outside [1, 100]: ignored
    for kw in (dict(length=0.0), dict(band=(0.2, 0.05)), dict(target=0.3), dict(limits=(0.5, 2))):
        args = {"current": None, "max_deflection": 0.01, "length": LINK} | kw
        with pytest.raises(ValueError, match="need"):
            auto_exaggeration(**args)


def test_the_camera_frames_the_whole_mechanism():
    rig = CONFIG.emulator.rig
    fov = math.radians(75.0)
    top = rig.l_2 * rig.L / rig.l_J  # the highest end-effector (the joint at l_2 above the rails)
    box = [(x, y) for x in (rig.x_10 - rig.stroke, rig.x_20 + rig.stroke) for y in (0.0, top)]
    for aspect in (1.3, 2.0):
        pos, look = camera_framing(rig, fov, aspect)
        assert pos[:2] == look[:2] and look[2] == 0.0 and pos[2] > 0  # along -z onto the plane
        half = pos[2] * math.tan(fov / 2)
        ndc = [(abs(x - look[0]) / (half * aspect), abs(y - look[1]) / half) for x, y in box]
        assert max(max(v) for v in ndc) <= 1.0  # rails, sleds and links are all in view
        assert max(max(v) for v in ndc) >= 0.8  # and fill it: not a speck in the middle
    with pytest.raises(ValueError, match="fov"):
        camera_framing(rig, 0.0)


def _max_deflection(bases, p) -> float:
    out = 0.0
    for tag in ("est", "true"):
        smp = link_sampling(bases[tag], 101)
        qe = np.array([p[f"qe_{tag}_{i}"] for i in range(1, smp.n_modes + 1)])
        out = max(out, float(np.max(np.abs(smp.shape @ qe))))
    return out


def test_the_exaggeration_is_automatic_until_a_user_sets_it(make_view, bases):
    view = make_view()  # default: automatic
    assert view.exaggeration_state() == {"exaggeration": 1.0, "exaggeration_auto": True}
    view.start()
    client = view._client
    length = CONFIG.emulator.rig.L
    p1 = pose()
    wait_drawn(view, client.write(400, p1) - 8)
    want = auto_exaggeration(None, _max_deflection(bases, p1), length)
    assert 1.0 < want < 100.0  # the pose's deflection is one the rule scales up
    wait_for(lambda: view.stats()["exaggeration"] == want, what="the automatic factor")
    seg, _ = expected_segments(bases["est"], p1, "est", exaggeration=want)
    wait_for(lambda: np.allclose(view.handles[EST_LINK].points, seg, atol=1e-6),
             what="the link drawn with the automatic factor")
    assert view.exaggeration_state() == {"exaggeration": want, "exaggeration_auto": True}
    wait_for(lambda: view.handles["/flexrig/label"].text == f"deflection drawn x{want:g} (auto)",
             what="the factor written in the scene")

    wire = WireClient(view.port)
    try:
        wire.send_camera()
        # viser's control panel is folded, its software-WebGL notice removed for this client,
        # the camera frames the mechanism
        wait_for(lambda: wire.find("GuiSetPanelCollapsedMessage", uuid="viser-control-panel",
                                   collapsed=True), what="the folded control panel")
        wait_for(lambda: wire.find("RemoveNotificationMessage",
                                   uuid="webgl-software-rendering"), what="the notice removed")
        cam = wait_for(lambda: wire.find("SetCameraPositionMessage"), what="the camera")[-1]
        fov = float(getattr(view.server.initial_camera, "fov", math.radians(75.0)))
        np.testing.assert_allclose(cam["position"], camera_framing(CONFIG.emulator.rig, fov)[0])

        # a user moves the slider: that factor wins, also when the deflection changes
        slider = wait_for(lambda: [m for m in wire.find("GuiSliderMessage")
                                   if m["props"]["label"].startswith("Deformation")],
                          what="the exaggeration slider")[-1]
        wire.send({"type": "GuiUpdateMessage", "uuid": slider["uuid"],
                   "updates": {"value": 3.0}})
        wait_for(lambda: view.exaggeration_state() == {"exaggeration": 3.0,
                                                        "exaggeration_auto": False},
                 what="the user's factor")
        p2 = pose(qe_est=(0.04, -0.01), qe_true=(0.04, -0.01, 0.002))
        wait_drawn(view, client.write(400, p2) - 8)
        seg3, _ = expected_segments(bases["est"], p2, "est", exaggeration=3.0)
        wait_for(lambda: np.allclose(view.handles[EST_LINK].points, seg3, atol=1e-6),
                 what="the new pose drawn at the user's factor")
        assert view.exaggeration_state()["exaggeration"] == 3.0
        box = [m for m in wire.find("GuiCheckboxMessage")
               if m["props"]["label"] == "Auto deformation"][-1]
        wait_for(lambda: wire.find("GuiUpdateMessage", uuid=box["uuid"]),
                 what="the Auto box unticked on the wire")
        assert wire.find("GuiUpdateMessage", uuid=box["uuid"])[-1]["updates"]["value"] is False

        # ticking Auto again: chosen automatically, from the largest deflection of the window
        wire.send({"type": "GuiUpdateMessage", "uuid": box["uuid"], "updates": {"value": True}})
        w = max(_max_deflection(bases, p1), _max_deflection(bases, p2))  # both within 3 s
        want2 = auto_exaggeration(None, w, length)
        assert want2 != want and want2 != 3.0
        wait_for(lambda: view.exaggeration_state() == {"exaggeration": want2,
                                                        "exaggeration_auto": True},
                 what="automatic again")
    finally:
        wire.close()
    view.set_exaggeration(20.0)  # the API sets it by hand too
    assert view.exaggeration_state() == {"exaggeration": 20.0, "exaggeration_auto": False}
    wait_for(lambda: view.stats()["exaggeration"] == 20.0, what="the API's factor kept")
    view.set_exaggeration_auto()
    wait_for(lambda: view.exaggeration_state() == {"exaggeration": want2,
                                                    "exaggeration_auto": True},
             what="automatic after set_exaggeration_auto")
    assert view.stats()["errors"] == 0, view.stats()["last_error"]
