"""The viser 3D view of the rig: rails, sleds, the short link, the long link drawn deformed from
the estimated state and (second shade, can be hidden) from the truth, and the desired /
estimated / true end-effector markers with bounded trails.

Runs in the web server process (the parent), never in the real-time loop: a daemon thread
reads the newest telemetry rows through ``client.reader(start="now")`` (a
:class:`server.loop.LoopClient`, or anything with that ``reader`` method), computes the
link shapes with :mod:`estimator_core.model.link_shape` and updates the viser scene nodes at
``rate_hz`` (25 Hz by default). The mode-shape bases are built once, from the loop's config:
the truth's ``modal_basis(emulator.truth_rig, emulator.family, emulator.n_modes)`` and the
estimator's ``modal_basis(emulator.rig, estimator.dae.family, estimator.dae.n_modes)``.
Telemetry channels used: s1/s2/alpha1/alpha2 and qe_1..n of ``_est`` and ``_true`` (modes beyond
the model's are NaN there and not read), ee_des/ee_est/ee_true x, y. A pose with a non-finite
entry hides its links until a finite one arrives.

The scene is in the rig's x-y plane (y up, z = 0), metres; the initial camera frames the whole
mechanism (rails, sleds, both links over the reachable workspace, :func:`camera_framing`).
GUI (viser panel, folded at start so that it does not cover the view): deformation
exaggeration, show truth, show trails. The exaggeration (x1 = true scale ... x100; the drawn
deflection is scaled, so with the clamped family the exaggerated joint leaves the short link's
end) is automatic by default (:func:`auto_exaggeration`: the largest deflection of the last
``AUTO_WINDOW_S`` seconds drawn as ~10 % of the link length, with hysteresis); moving the
slider (or :meth:`ViserView.set_exaggeration`) sets it by hand until "Auto deformation" is
ticked again. The factor in effect is written in the scene (a label under the rails), on the
slider, and in :meth:`ViserView.exaggeration_state` (``GET /api/state`` -> ``view``). The
viser client's own browser notice about software WebGL rendering is removed for every client
(the dashboard explains that case itself), so nothing covers the view.

viser is imported lazily (in :meth:`ViserView.start`), so importing this module is cheap.

Port handling: viser silently moves to the next free port when the requested one is busy.
:meth:`ViserView.start` therefore first checks that ``port`` can be bound on ``host``
(:func:`check_port_free`) and, after viser started, that viser got exactly that port; otherwise
it stops viser and raises :class:`PortUnavailableError` ("viser port 8080 on 127.0.0.1 is in
use; choose another with --viser-port"). ``port=0`` takes any free port (see
:attr:`ViserView.port`).

Speed: :meth:`ViserView.stats` reports the achieved update rate and the time per update
(mean, p95, max over the last updates); tests never assert on them.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from typing import Any

import numpy as np

from estimator_core.model.link_shape import (
    LinkSampling,
    link_sampling,
    long_link_points,
    short_link_points,
    sled_points,
)
from server.ports import PortUnavailableError, check_port_free
from server.settings import is_port
from server.telemetry import CHANNEL_INDEX, SAMPLE_RATE_HZ

log = logging.getLogger(__name__)

DEFAULT_RATE_HZ = 25.0
RATE_RANGE = (1.0, 60.0)  # Hz
DEFAULT_TRAIL_S = 3.0  # s of rig time per trail
TRAIL_RANGE = (0.0, 60.0)
DEFAULT_TRAIL_HZ = 50.0  # trail points per second of rig time
EXAGGERATION_RANGE = (1.0, 100.0)
AUTO_TARGET = 0.10  # automatic exaggeration: the largest deflection drawn as 10 % of L ...
AUTO_BAND = (0.05, 0.20)  # ... and kept while it stays drawn within 5-20 % of L (hysteresis)
AUTO_WINDOW_S = 3.0  # s of rig time over which the largest deflection is taken
CAMERA_ASPECT = 1.3  # width / height the initial camera frames the mechanism for
VISER_NOTICES = ("webgl-software-rendering",)  # ids of the viser client's own notices
READ_HZ = 500.0  # ring rows read (decimated): the newest drawn row is <= 2 ms old
STATS_WINDOW_S = 2.0  # achieved rate over the last 2 s of ticks
DURATION_WINDOW = 500  # per-update times kept for the statistics

# colours (RGB 0..255): estimate, truth (second shade), desired, rails
COLOR_EST = (31, 100, 200)
COLOR_TRUE = (245, 140, 40)
COLOR_DES = (40, 160, 70)
COLOR_RAIL = (110, 110, 110)
COLOR_JOINT = (40, 40, 40)

ROOT = "/flexrig"
TRUTH = f"{ROOT}/truth"
NODE_NAMES: tuple[str, ...] = (
    f"{ROOT}/grid", f"{ROOT}/rails",
    f"{ROOT}/est/sled_1", f"{ROOT}/est/sled_2", f"{ROOT}/est/short_link",
    f"{ROOT}/est/long_link", f"{ROOT}/est/joint",
    f"{ROOT}/markers/ee_des", f"{ROOT}/markers/ee_est",
    f"{ROOT}/trails/ee_des", f"{ROOT}/trails/ee_est",
    TRUTH, f"{TRUTH}/sled_1", f"{TRUTH}/sled_2", f"{TRUTH}/short_link", f"{TRUTH}/long_link",
    f"{TRUTH}/ee_true", f"{TRUTH}/trail_ee_true", f"{ROOT}/label",
)

_MARKERS = ("ee_des", "ee_est", "ee_true")


class _Trail:
    """The last ``capacity`` points of a marker (bounded)."""

    def __init__(self, capacity: int):
        self.capacity = int(capacity)
        self.points = np.empty((0, 2))

    def clear(self) -> None:
        self.points = np.empty((0, 2))

    def extend(self, pts: np.ndarray) -> None:
        if self.capacity == 0 or pts.shape[0] == 0:
            return
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if pts.shape[0]:
            self.points = np.concatenate([self.points, pts])[-self.capacity:]


def _polyline_segments(pts: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(n, 2) polyline in the plane z = 0 -> (n - 1, 2, 3) float32 line segments."""
    n = pts.shape[0]
    if n < 2:
        pts = np.repeat(pts[:1] if n else np.zeros((1, 2)), 2, axis=0)
        n = 2
    if out is None or out.shape != (n - 1, 2, 3):
        out = np.zeros((n - 1, 2, 3), dtype=np.float32)
    out[:, 0, :2] = pts[:-1]
    out[:, 1, :2] = pts[1:]
    return out


def _xyz(p) -> tuple[float, float, float]:
    return (float(p[0]), float(p[1]), 0.0)


def _check_number(name: str, value, lo: float, hi: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number in [{lo:g}, {hi:g}], got {value!r}") from None
    if isinstance(value, bool) or not (math.isfinite(v) and lo <= v <= hi):
        raise ValueError(f"{name} must be a number in [{lo:g}, {hi:g}], got {value!r}")
    return v


def _two_significant(x: float) -> float:
    if x <= 0:
        return x
    digits = 1 - int(math.floor(math.log10(x)))
    return round(x, digits)


def auto_exaggeration(current: float | None, max_deflection: float, length: float, *,
                      target: float = AUTO_TARGET, band: tuple[float, float] = AUTO_BAND,
                      limits: tuple[float, float] = EXAGGERATION_RANGE) -> float:
    """The deflection factor to draw with, chosen automatically (pure).

    ``max_deflection`` [m]: the largest |w| of the long link over the last seconds; ``length``
    [m]: the link length L. The factor draws that deflection as ``target`` x L, rounded to two
    significant digits and clamped to ``limits``. Hysteresis: ``current`` (the factor drawn
    now; None: none yet) is kept while ``current * max_deflection`` stays within ``band`` x L,
    so a deflection that wanders about does not make the drawing flicker; at a limit the factor
    stays there. A non-finite or negative ``max_deflection`` keeps ``current`` (the lower limit
    without one); zero deflection draws at the upper limit."""
    lo, hi = limits
    if not (0.0 < target and 0.0 <= band[0] < target < band[1] and 1.0 <= lo <= hi
            and length > 0):
        raise ValueError(f"need 0 <= band[0] < target < band[1], 1 <= lo <= hi and length > 0, "
                         f"got target {target!r}, band {band!r}, limits {limits!r}, length "
                         f"{length!r}")
    if current is not None and not (math.isfinite(current) and lo <= current <= hi):
        current = None
    if not (math.isfinite(max_deflection) and max_deflection >= 0.0):
        return lo if current is None else current
    if current is not None:
        drawn = current * max_deflection / length
        if band[0] <= drawn <= band[1]:
            return current
        if (drawn < band[0] and current >= hi) or (drawn > band[1] and current <= lo):
            return current  # already at the limit the wanted factor lies beyond
    if max_deflection == 0.0:
        return hi
    return float(min(max(_two_significant(target * length / max_deflection), lo), hi))


def camera_framing(rig, fov: float, aspect: float = CAMERA_ASPECT,
                   margin: float = 0.05) -> tuple[tuple[float, float, float],
                                                  tuple[float, float, float]]:
    """Initial camera (position, look_at) looking along -z at the whole mechanism: both rails
    with their sleds over the full stroke and the links over the reachable workspace (the
    end-effector at most l_2 L / l_J above the rails). ``fov``: vertical field of view [rad];
    ``aspect``: the width / height the view is framed for."""
    if not (0.0 < fov < math.pi and aspect > 0 and margin >= 0):
        raise ValueError(f"need 0 < fov < pi, aspect > 0, margin >= 0; got {fov!r}, "
                         f"{aspect!r}, {margin!r}")
    sled = 0.03  # half a sled
    x0, x1 = rig.x_10 - rig.stroke - sled, rig.x_20 + rig.stroke + sled
    y0, y1 = -0.08, min(rig.L, rig.l_2 * rig.L / rig.l_J) + 0.05  # label below, tip above
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    t = math.tan(0.5 * fov)
    dist = (1.0 + margin) * max(0.5 * (y1 - y0) / t, 0.5 * (x1 - x0) / (t * aspect))
    return (cx, cy, dist), (cx, cy, 0.0)


class ViserView:
    """The live 3D view (see the module docstring).

    ``client``: has ``reader(start="now") -> RingReader`` (a LoopClient). ``config``: the
    loop's :class:`rig_emulator.loop.closedloop.ClosedLoopConfig` (only its ``emulator`` and
    ``estimator.dae`` fields are read). ``host``/``port``: where viser listens (``port=0``: any
    free port). ``rate_hz``: scene updates per second, in [1, 60]. ``trail_s``: seconds of rig
    time each end-effector trail keeps (0: no trails), sampled at ``trail_hz``.
    ``exaggeration``: None (default) chooses the deflection factor automatically
    (:func:`auto_exaggeration`); a number in [1, 100] starts with that factor set by hand.
    ``show_truth`` / ``show_trails``: the GUI's initial values.
    ``truth_basis`` / ``estimator_basis``: prebuilt ModalBasis objects (else built from config).

    :meth:`start` (raises :class:`PortUnavailableError` when the port is not usable),
    :meth:`stop` (idempotent; a stopped view cannot be restarted), :meth:`stats`.
    """

    def __init__(self, client, config, *, host: str, port: int,
                 rate_hz: float = DEFAULT_RATE_HZ, trail_s: float = DEFAULT_TRAIL_S,
                 trail_hz: float = DEFAULT_TRAIL_HZ, n_points: int = 101,
                 exaggeration: float | None = None, show_truth: bool = True,
                 show_trails: bool = True,
                 label: str = "flexrig", truth_basis=None, estimator_basis=None):
        if not hasattr(client, "reader"):
            raise TypeError("client must have a reader(start=...) method (a LoopClient)")
        if not isinstance(host, str) or not host:
            raise ValueError(f"host must be a non-empty string, got {host!r}")
        if not is_port(port, allow_zero=True):
            raise ValueError(f"port must be an integer in [0, 65535] (0: any free port), "
                             f"got {port!r}")
        self.rate_hz = _check_number("rate_hz", rate_hz, *RATE_RANGE)
        self.trail_s = _check_number("trail_s", trail_s, *TRAIL_RANGE)
        self.trail_hz = _check_number("trail_hz", trail_hz, 1.0, 1000.0)
        self._auto = exaggeration is None  # the factor is chosen automatically
        self._manual = (1.0 if exaggeration is None
                        else _check_number("exaggeration", exaggeration, *EXAGGERATION_RANGE))
        self._factor = self._manual  # the factor drawn now
        self._factor_auto: float | None = None  # the last automatic choice (hysteresis)
        self._slider_shown = self._factor  # what the view last wrote into its GUI
        self._auto_shown = self._auto
        self._label_shown: str | None = None
        self._defl: collections.deque[tuple[float, float]] = collections.deque()
        for name in ("s1_est", "s2_est", "alpha1_est", "alpha2_est", "qe_est_1", "s1_true",
                     "s2_true", "alpha1_true", "alpha2_true", "qe_true_1", "ee_des_x",
                     "ee_est_x", "ee_true_x", "k"):
            if name not in CHANNEL_INDEX:
                raise ValueError(f"telemetry has no channel {name!r} (server.telemetry."
                                 f"TELEMETRY_CHANNELS); the view needs it")
        self._client = client
        self.config = config
        self.host = host
        self.requested_port = int(port)
        self.label = label
        self._show_truth0 = bool(show_truth)
        self._show_trails0 = bool(show_trails)

        from estimator_core.model.modes import modal_basis

        emu = config.emulator
        dae = config.estimator.dae
        self.truth_basis = truth_basis or modal_basis(emu.truth_rig, emu.family, emu.n_modes)
        self.estimator_basis = estimator_basis or modal_basis(emu.rig, dae.family, dae.n_modes)
        self.rig = emu.rig
        self._smp: dict[str, LinkSampling] = {
            "est": link_sampling(self.estimator_basis, n_points),
            "true": link_sampling(self.truth_basis, n_points),
        }
        ci = CHANNEL_INDEX
        self._cols: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for tag, smp in self._smp.items():
            n = smp.n_modes
            q_names = [f"alpha1_{tag}", f"alpha2_{tag}", *(f"qe_{tag}_{i}"
                                                           for i in range(1, n + 1))]
            missing = [c for c in q_names if c not in ci]
            if missing:
                raise ValueError(f"telemetry lacks {missing} for the {tag} model's {n} modes")
            self._cols[tag] = (np.array([ci[c] for c in q_names]),
                               np.array([ci[f"s1_{tag}"], ci[f"s2_{tag}"]]))
        self._marker_cols = {m: np.array([ci[f"{m}_x"], ci[f"{m}_y"]]) for m in _MARKERS}
        self._k_col = ci["k"]
        self._sample_rate = SAMPLE_RATE_HZ
        self._read_hz = min(READ_HZ, self._sample_rate)
        read_step = max(1, int(round(self._sample_rate / self._read_hz)))
        self._trail_step = max(read_step, int(round(self._sample_rate / self.trail_hz
                                                    / read_step)) * read_step)
        cap = int(round(self.trail_s * self._sample_rate / self._trail_step))
        self._trails = {m: _Trail(cap) for m in _MARKERS}
        self._pts = {tag: np.empty((smp.n_points, 2)) for tag, smp in self._smp.items()}
        self._segs: dict[str, np.ndarray | None] = {"est": None, "true": None}

        self._server = None
        self._reader = None
        self._thread: threading.Thread | None = None
        self._stop_event = threading.Event()
        self._stopped = False
        self._h: dict[str, Any] = {}
        self._gui: dict[str, Any] = {}
        self._port: int | None = None
        self._lock = threading.Lock()
        self._tick_times: collections.deque[float] = collections.deque(
            maxlen=int(STATS_WINDOW_S * self.rate_hz) + 1)
        self._durations: collections.deque[float] = collections.deque(maxlen=DURATION_WINDOW)
        self._counts = dict(ticks=0, updates=0, late_ticks=0, rows_read=0, gap_samples=0,
                            missing_est=0, missing_true=0, errors=0, trail_resets=0)
        self._last_k: int | None = None
        self._last_row: np.ndarray | None = None
        self._drawn_controls: tuple[float, bool, bool] | None = None
        self._last_error: str | None = None

    # ------------------------------------------------------------------------- life cycle
    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def port(self) -> int | None:
        """The port viser listens on (None before start)."""
        return self._port

    @property
    def url(self) -> str | None:
        if self._port is None:
            return None
        host = "localhost" if self.host in ("0.0.0.0", "::") else self.host
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self._port}"

    @property
    def server(self):
        """The :class:`viser.ViserServer` (None before start)."""
        return self._server

    @property
    def handles(self) -> dict[str, Any]:
        """Scene node handles by name (:data:`NODE_NAMES`)."""
        return dict(self._h)

    def start(self) -> ViserView:
        """Start viser on host:port, build the scene, start the update thread. Raises
        :class:`PortUnavailableError` (nothing left running) when the port is not usable."""
        if self._stopped:
            raise RuntimeError("this ViserView was stopped; create a new one to start again")
        if self._server is not None:
            raise RuntimeError("ViserView already started")
        port = self.requested_port
        if port != 0:
            check_port_free(self.host, port)
        import viser

        server = viser.ViserServer(host=self.host, port=port, label=self.label, verbose=False)
        try:
            got = int(server.get_port())
            if port != 0 and got != port:
                raise PortUnavailableError(
                    f"viser port {port} on {self.host} is in use; choose another with "
                    f"--viser-port (viser moved to port {got} and was stopped)",
                    self.host, port, got)
            self._server = server
            self._port = got
            self._build_scene()
            self._reader = self._client.reader(start="now")
        except BaseException:
            self._server = None
            self._port = None
            server.stop()
            raise
        self._thread = threading.Thread(target=self._run, name="flexrig-viser-view",
                                        daemon=True)
        self._thread.start()
        log.info("viser view on %s (%g Hz)", self.url, self.rate_hz)
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the update thread and viser (idempotent)."""
        self._stopped = True
        self._stop_event.set()
        th = self._thread
        if th is not None and th is not threading.current_thread():
            th.join(timeout)
            if th.is_alive():
                log.warning("viser view thread did not stop within %.1f s", timeout)
        server, self._server = self._server, None
        if server is not None:
            server.stop()

    def __enter__(self) -> ViserView:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------------------- controls
    def set_exaggeration(self, value: float) -> None:
        """Set the deformation exaggeration by hand, in [1, 100] (1 = true scale): it stays
        until :meth:`set_exaggeration_auto` (or the GUI's Auto box) turns automatic again;
        also moves the GUI slider."""
        v = _check_number("exaggeration", value, *EXAGGERATION_RANGE)
        with self._lock:
            self._auto, self._manual, self._factor = False, v, v
        self._show_exaggeration()

    def set_exaggeration_auto(self, auto: bool = True) -> None:
        """Choose the exaggeration automatically again (True), or keep the current factor as a
        manual setting (False)."""
        with self._lock:
            if auto and not self._auto:
                self._factor_auto = None  # choose afresh
            if not auto and self._auto:
                self._manual = self._factor
            self._auto = bool(auto)
        self._choose_exaggeration()
        self._show_exaggeration()

    def exaggeration_state(self) -> dict[str, Any]:
        """The deflection factor drawn now and whether it is chosen automatically."""
        with self._lock:
            return {"exaggeration": float(self._factor), "exaggeration_auto": bool(self._auto)}

    def set_show_truth(self, show: bool) -> None:
        if "show_truth" in self._gui:
            self._gui["show_truth"].value = bool(show)
        self._show_truth0 = bool(show)

    def set_show_trails(self, show: bool) -> None:
        if "show_trails" in self._gui:
            self._gui["show_trails"].value = bool(show)
        self._show_trails0 = bool(show)

    def _controls(self) -> tuple[float, bool, bool]:
        g = self._gui
        with self._lock:
            ex = float(self._factor)
        if not g:
            return ex, self._show_truth0, self._show_trails0
        return ex, bool(g["show_truth"].value), bool(g["show_trails"].value)

    # the exaggeration: GUI input (polled), the automatic choice, what the view shows
    def _poll_exaggeration(self) -> None:
        """A user's input in the GUI: the Auto box ticked or unticked, the slider moved (a
        moved slider sets the factor by hand)."""
        g = self._gui
        if not g:
            return
        try:
            auto = bool(g["exaggeration_auto"].value)
            value = float(g["exaggeration"].value)
        except (TypeError, ValueError):
            return
        lo, hi = EXAGGERATION_RANGE
        with self._lock:
            if auto != self._auto_shown:
                if auto and not self._auto:
                    self._factor_auto = None
                if not auto and self._auto:
                    self._manual = self._factor
                self._auto = self._auto_shown = auto
            elif math.isfinite(value) and abs(value - self._slider_shown) > 1e-6:
                self._auto = False
                self._manual = self._factor = min(max(value, lo), hi)
                self._slider_shown = value

    def _note_deflection(self, row: np.ndarray, k: int) -> None:
        """Remember the largest deflection |w| [m] of the long link (estimate and truth) in
        this row for the window of the automatic choice."""
        w = math.nan
        for tag, smp in self._smp.items():
            pose = self._pose(tag, row)
            if pose is None or smp.n_modes == 0:
                continue
            v = float(np.max(np.abs(smp.shape @ pose[0][2:])))
            w = v if not w >= v else w
        t = k / self._sample_rate
        with self._lock:
            d = self._defl
            if d and t < d[-1][0]:  # the writer restarted
                d.clear()
            if math.isfinite(w):
                d.append((t, w))
            while d and d[0][0] < t - AUTO_WINDOW_S:
                d.popleft()

    def _choose_exaggeration(self) -> float:
        with self._lock:
            if self._auto:
                w = max((v for _, v in self._defl), default=math.nan)
                self._factor = self._factor_auto = auto_exaggeration(self._factor_auto, w,
                                                                     self.rig.L)
            else:
                self._factor = self._manual
            return self._factor

    def _show_exaggeration(self) -> None:
        """The factor in effect on the slider, the Auto box and the scene's label."""
        with self._lock:
            factor, auto = self._factor, self._auto
        g = self._gui
        if g:
            slider, box = g["exaggeration"], g["exaggeration_auto"]
            # never overwrite a user's input that arrived since the last poll (next tick's)
            if abs(float(slider.value) - self._slider_shown) <= 1e-6 \
                    and abs(float(slider.value) - factor) > 1e-6:
                slider.value = factor
                self._slider_shown = factor
            if bool(box.value) == self._auto_shown and bool(box.value) != auto:
                box.value = auto
                self._auto_shown = auto
        text = f"deflection drawn x{factor:g} ({'auto' if auto else 'manual'})"
        label = self._h.get(f"{ROOT}/label")
        if label is not None and text != self._label_shown:
            label.text = text
            self._label_shown = text

    # ------------------------------------------------------------------------- statistics
    def stats(self) -> dict[str, Any]:
        """Achieved update rate [Hz] (over the last ~2 s), time per update [ms] (mean, p95,
        max over the last 500 updates), counters and the current controls."""
        with self._lock:
            times = list(self._tick_times)
            durs = np.array(self._durations) if self._durations else None
            counts = dict(self._counts)
            last_k, last_error = self._last_k, self._last_error
        rate = ((len(times) - 1) / (times[-1] - times[0])
                if len(times) >= 2 and times[-1] > times[0] else None)
        ex, truth, trails = self._controls()
        server = self._server
        try:
            clients = len(server.get_clients()) if server is not None else 0
        except Exception:  # noqa: BLE001 - statistics never raise
            clients = 0
        return {
            "running": self.running, "host": self.host, "port": self._port, "url": self.url,
            "target_hz": self.rate_hz, "rate_hz": rate,
            "update_ms_mean": float(durs.mean() * 1e3) if durs is not None else None,
            "update_ms_p95": float(np.percentile(durs, 95) * 1e3) if durs is not None else None,
            "update_ms_max": float(durs.max() * 1e3) if durs is not None else None,
            **counts, "last_k": last_k, "last_error": last_error, "clients": clients,
            "exaggeration": ex, "exaggeration_auto": self.exaggeration_state()[
                "exaggeration_auto"], "show_truth": truth, "show_trails": trails,
            "trail_points": {m: int(t.points.shape[0]) for m, t in self._trails.items()},
            "trail_capacity": next(iter(self._trails.values())).capacity,
            "truth_modes": self._smp["true"].n_modes, "estimator_modes": self._smp["est"].n_modes,
        }

    # ------------------------------------------------------------------------- scene
    def _build_scene(self) -> None:
        sv = self._server
        rig = self.rig
        sc = sv.scene
        sc.set_up_direction("+y")
        cx = 0.5 * (rig.x_10 + rig.x_20)
        fov = float(getattr(sv.initial_camera, "fov", math.radians(75.0)))
        position, look_at = camera_framing(rig, fov)
        sv.initial_camera.position = position
        sv.initial_camera.look_at = look_at
        h = self._h
        h[f"{ROOT}/grid"] = sc.add_grid(f"{ROOT}/grid", width=1.6, height=1.2, plane="xy",
                                        cell_size=0.1, section_size=0.5,
                                        position=(cx, 0.5, -0.01), shadow_opacity=0.0)
        rails = []
        tick = 0.02
        for x0 in (rig.x_10, rig.x_20):
            a, b = x0 - rig.stroke, x0 + rig.stroke
            rails += [((a, 0, 0), (b, 0, 0)), ((a, -tick, 0), (a, tick, 0)),
                      ((b, -tick, 0), (b, tick, 0))]
        h[f"{ROOT}/rails"] = sc.add_line_segments(f"{ROOT}/rails", np.array(rails, dtype=float),
                                                  COLOR_RAIL, thickness=0.004)
        sled = (0.06, 0.03, 0.03)
        zero_segs = np.zeros((1, 2, 3))
        for tag, color, base in (("est", COLOR_EST, f"{ROOT}/est"), ("true", COLOR_TRUE, TRUTH)):
            wire = tag == "true"
            if wire:
                h[TRUTH] = sc.add_frame(TRUTH, show_axes=False, visible=self._show_truth0)
            for i, x0 in enumerate((rig.x_10, rig.x_20), start=1):
                h[f"{base}/sled_{i}"] = sc.add_box(f"{base}/sled_{i}", color=color,
                                                   dimensions=sled, wireframe=wire,
                                                   position=(x0, 0.0, 0.0))
            h[f"{base}/short_link"] = sc.add_line_segments(
                f"{base}/short_link", zero_segs, color, thickness=0.006 if wire else 0.010)
            h[f"{base}/long_link"] = sc.add_line_segments(
                f"{base}/long_link", _polyline_segments(np.zeros((self._smp[tag].n_points, 2))),
                color, thickness=0.004 if wire else 0.007)
        h[f"{ROOT}/est/joint"] = sc.add_icosphere(f"{ROOT}/est/joint", radius=0.008,
                                                  color=COLOR_JOINT)
        for m, color, name in (("ee_des", COLOR_DES, f"{ROOT}/markers/ee_des"),
                               ("ee_est", COLOR_EST, f"{ROOT}/markers/ee_est"),
                               ("ee_true", COLOR_TRUE, f"{TRUTH}/ee_true")):
            h[name] = sc.add_icosphere(name, radius=0.012 if m == "ee_des" else 0.010,
                                       color=color, visible=False)
            trail = (f"{TRUTH}/trail_ee_true" if m == "ee_true" else f"{ROOT}/trails/{m}")
            h[trail] = sc.add_line_segments(trail, zero_segs, color, thickness=0.002,
                                            visible=False)
        h[f"{ROOT}/label"] = sc.add_label(
            f"{ROOT}/label", "deflection drawn x1", position=(rig.x_10 - rig.stroke, -0.05, 0.0))
        gui = sv.gui
        self._fold_panel(gui)
        gui.add_markdown(
            "**flexrig** live view (x-y plane, y up). Blue: estimate; orange: truth; "
            "green: desired end-effector. Trails: last "
            f"{self.trail_s:g} s of rig time.")
        self._gui["exaggeration_auto"] = gui.add_checkbox(
            "Auto deformation", self._auto,
            hint=f"Draw the largest deflection of the last {AUTO_WINDOW_S:g} s as "
                 f"~{AUTO_TARGET:.0%} of the link length; moving the slider sets it by hand")
        self._gui["exaggeration"] = gui.add_slider(
            "Deformation x", min=EXAGGERATION_RANGE[0], max=EXAGGERATION_RANGE[1], step=0.1,
            initial_value=self._factor,
            hint="Scales the drawn deflection of the long link (1 = true scale)")
        self._slider_shown = float(self._gui["exaggeration"].value)
        self._auto_shown = bool(self._gui["exaggeration_auto"].value)
        self._gui["show_truth"] = gui.add_checkbox("Show truth", self._show_truth0)
        self._gui["show_trails"] = gui.add_checkbox("Show trails", self._show_trails0)
        sv.on_client_connect(self._on_client_connect)
        self._show_exaggeration()

    @staticmethod
    def _fold_panel(gui) -> None:
        """viser's control panel folded (a bar the user can open), no share button: the
        panel would otherwise cover most of an embedded view."""
        import warnings

        try:
            gui.configure_theme(show_share_button=False, control_width="small")
        except TypeError:  # an older viser without these options
            pass
        panel = getattr(gui, "main_panel", None)
        if panel is not None and hasattr(panel, "minimize"):
            panel.dock_left()  # folded to a strip beside the view, not over it
            panel.minimize()
        else:  # older viser: the collapsible layout
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                gui.configure_theme(control_layout="collapsible", show_share_button=False)

    @staticmethod
    def _on_client_connect(client) -> None:
        """Remove the viser client's own notices (software WebGL rendering): they sit on top
        of the view, and the dashboard says so itself."""
        try:
            from viser._messages import RemoveNotificationMessage

            conn = client._websock_connection
        except (ImportError, AttributeError):  # another viser: nothing to remove
            return
        for notice in VISER_NOTICES:
            conn.queue_message(RemoveNotificationMessage(notice))

    # ------------------------------------------------------------------------- update loop
    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        n_err = 0
        while not self._stop_event.is_set():
            t0 = time.perf_counter()
            try:
                updated = self._tick()
            except Exception as e:  # noqa: BLE001 - the view must keep running
                updated = False
                n_err += 1
                with self._lock:
                    self._counts["errors"] += 1
                    self._last_error = f"{type(e).__name__}: {e}"
                if n_err == 1 or n_err % 1000 == 0:
                    log.exception("viser view update failed (%d so far)", n_err)
            dt = time.perf_counter() - t0
            now = time.monotonic()
            with self._lock:
                self._counts["ticks"] += 1
                self._tick_times.append(now)
                if updated:
                    self._counts["updates"] += 1
                    self._durations.append(dt)
            next_t += period
            wait = next_t - now
            if wait <= 0:
                with self._lock:
                    self._counts["late_ticks"] += 1
                next_t = now  # slip: no burst of catch-up ticks
                wait = 0.0
            self._stop_event.wait(wait)

    def _tick(self) -> bool:
        """One update: read the new rows, extend the trails, redraw. False if nothing new."""
        read = self._reader.read_new(decimate_to_hz=self._read_hz)
        n = read.rows.shape[0]
        with self._lock:
            self._counts["rows_read"] += n
            self._counts["gap_samples"] += int(read.gap)
        self._poll_exaggeration()
        if n:
            self._note_deflection(read.rows[-1], int(read.k[-1]))
        self._choose_exaggeration()
        self._show_exaggeration()
        if n == 0:
            # nothing new (loop halted or stopped): redraw only when a control changed
            if self._last_row is None or self._controls() == self._drawn_controls:
                return False
            with self._server.atomic():
                self._draw(self._last_row)
            return True
        rows, ks = read.rows, read.k
        k_last = int(ks[-1])
        if self._last_k is not None and k_last < self._last_k:  # the writer restarted
            for t in self._trails.values():
                t.clear()
            with self._lock:
                self._counts["trail_resets"] += 1
        if self._trails["ee_des"].capacity:
            sel = rows[ks % self._trail_step == 0]
            for m, cols in self._marker_cols.items():
                self._trails[m].extend(sel[:, cols])
        self._last_row = rows[-1].copy()
        with self._server.atomic():
            self._draw(self._last_row)
        with self._lock:
            self._last_k = k_last
        return True

    def _pose(self, tag: str, row: np.ndarray):
        qc, sc = self._cols[tag]
        q, s = row[qc], row[sc]
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(s))):
            return None
        return q, s

    def _draw(self, row: np.ndarray) -> None:
        h = self._h
        ex, show_truth, show_trails = self._drawn_controls = self._controls()
        h[TRUTH].visible = show_truth
        for tag, base in (("est", f"{ROOT}/est"), ("true", TRUTH)):
            if tag == "true" and not show_truth:
                continue
            pose = self._pose(tag, row)
            names = [f"{base}/long_link", f"{base}/short_link", f"{base}/sled_1",
                     f"{base}/sled_2"] + ([f"{ROOT}/est/joint"] if tag == "est" else [])
            if pose is None:
                with self._lock:
                    self._counts[f"missing_{tag}"] += 1
                for nm in names:
                    h[nm].visible = False
                continue
            q, s = pose
            smp = self._smp[tag]
            pts = long_link_points(smp, q, s, exaggeration=ex, out=self._pts[tag])
            self._segs[tag] = _polyline_segments(pts, self._segs[tag])
            h[f"{base}/long_link"].points = self._segs[tag]
            short = short_link_points(smp, q, s)
            h[f"{base}/short_link"].points = _polyline_segments(short)
            sleds = sled_points(smp, s)
            h[f"{base}/sled_1"].position = _xyz(sleds[0])
            h[f"{base}/sled_2"].position = _xyz(sleds[1])
            if tag == "est":
                h[f"{ROOT}/est/joint"].position = _xyz(short[1])
            for nm in names:
                h[nm].visible = True
        for m in _MARKERS:
            if m == "ee_true" and not show_truth:
                continue
            marker = f"{TRUTH}/ee_true" if m == "ee_true" else f"{ROOT}/markers/{m}"
            trail = f"{TRUTH}/trail_ee_true" if m == "ee_true" else f"{ROOT}/trails/{m}"
            p = row[self._marker_cols[m]]
            ok = bool(np.all(np.isfinite(p)))
            if ok:
                h[marker].position = _xyz(p)
            h[marker].visible = ok
            tr = self._trails[m]
            if show_trails and tr.capacity and tr.points.shape[0]:
                pts = np.concatenate([tr.points, p[None]]) if ok else tr.points
                h[trail].points = _polyline_segments(pts)
                h[trail].visible = pts.shape[0] >= 2
            else:
                h[trail].visible = False


__all__ = ["NODE_NAMES", "PortUnavailableError", "ViserView", "auto_exaggeration",
           "camera_framing", "check_port_free"]
