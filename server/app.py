"""The HTTP side of ``flexrig serve``: a FastAPI app built by :func:`create_app` from
:class:`server.settings.Settings`.

The app owns a :class:`Runtime` (the loop process and its client, the trajectory planner, the
3D view and the telemetry hub), started in the app's lifespan and stopped on shutdown; nothing
is created at import time. Every loop command and every planning call runs in the thread
pool, never on the event loop.

Errors: every error reply is ``{"error": {"status", "kind", "message", "errors"?}}`` where
``message`` says what was wrong and what is allowed; ``kind`` is one of ``validation`` (422,
the body did not parse; ``errors`` lists ``{"field", "message"}``), ``rejected`` (422, the
planner or the loop refused the values), ``conflict`` (409), ``unauthorized`` (401),
``not_found`` (404), ``method_not_allowed`` (405), ``unavailable`` (503, the loop is not
running), ``timeout`` (504) and ``internal`` (500). A rejected request changes nothing.
"""

from __future__ import annotations

import logging
import secrets
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any

from fastapi import Body, Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse
from fastapi.routing import APIRoute
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from estimator_core.params import HOME_POSE
from server.api_models import (
    TRAJECTORY_MODELS,
    AppliedGainsReply,
    AppliedReply,
    ConfigReply,
    ControllerUpdate,
    ErrorReply,
    EstimatorUpdate,
    FaultRequest,
    GainsReply,
    GainsUpdate,
    HealthReply,
    StateReply,
    StopRequest,
    TrajectoryReply,
    TrajectoryRequest,
    allowed_fields,
    gain_bounds,
    given_fields,
)
from server.jsonable import jsonable as _jsonable
from server.protocol import (
    ClearFault,
    ClearFaults,
    Command,
    GetFaults,
    GetGains,
    GetState,
    InjectFault,
    LoopState,
    Reply,
    ResetEstimator,
    SetController,
    SetEstimator,
    SetGains,
    StartTrajectory,
    Stop,
    to_plain,
)
from server.settings import Settings

log = logging.getLogger("flexrig.server")

WEB_DIR = Path(__file__).resolve().parent.parent / "web"
MAX_HEARTBEAT_AGE_S = 0.100
DEFAULT_MODE = "paper+damping"  # the controller mode the service starts in (switched off)
COMMAND_TIMEOUT_S = 5.0
START_TIMEOUT_S = 900.0  # a cold numba cache compiles in the loop process (1-2 min)
REPLY_STATUS = {"invalid": (422, "rejected"), "conflict": (409, "conflict"),
                "internal": (500, "internal")}
NOT_BUILT_HTML = """<!doctype html>
<html><head><meta charset="utf-8"><title>flexrig</title></head>
<body><h1>flexrig</h1>
<p>The dashboard is not built: <code>web/index.html</code> is missing.</p>
<p>The REST API is at <a href="/docs">/docs</a>; the state at
<a href="/api/state">/api/state</a>.</p></body></html>
"""


class ApiError(Exception):
    """An error reply: HTTP status, kind and a human message."""

    def __init__(self, status: int, kind: str, message: str, *,
                 headers: dict[str, str] | None = None, **extra: Any):
        super().__init__(message)
        self.status, self.kind, self.message, self.extra = status, kind, message, extra
        self.headers = headers


# ----------------------------------------------------------------------------- runtime


class Runtime:
    """What one app runs: the loop process and its client, the planner, the 3D view and the
    telemetry hub. ``loop``: an already started LoopProcess to share (its owner stops it)."""

    def __init__(self, settings: Settings, loop=None):
        self.settings = settings
        self.process = loop
        self.owns_loop = loop is None
        self.config = None  # the loop's ClosedLoopConfig, once started
        self.client = None
        self.planner = None
        self.planning = None  # the server.planning module (its exception classes)
        self.viser = None
        self.viser_port: int | None = None
        self.hub = None
        self.startup_error: Exception | None = None

    def start(self) -> None:
        """Start the loop process (blocks until its kernels are loaded) and the planner."""
        from estimator_core.control.controller import ControllerParameters
        from rig_emulator.loop.closedloop import ClosedLoopConfig
        from rig_emulator.plant.emulator import EmulatorConfig
        from server import planning
        from server.loop import LoopProcess

        if self.process is None:
            # in mode paper+damping (its gains: P 10, D 10, K 6), switched off: switching it
            # on without naming a mode uses that mode; the truth model is the settings' (fixed
            # for the server's life)
            config = ClosedLoopConfig(controller=ControllerParameters.for_mode(DEFAULT_MODE),
                                      emulator=EmulatorConfig(truth=self.settings.truth))
            self.process = LoopProcess(config, seed=self.settings.seed,
                                       speed=self.settings.speed, ee_start=HOME_POSE,
                                       controller_mode=DEFAULT_MODE)
        self.config = self.process.settings.config or ClosedLoopConfig()
        self.planning = planning
        self.planner = planning.TrajectoryPlanner(self.config)
        with ThreadPoolExecutor(max_workers=1) as pool:
            # the first shaped request would compile kernels: do it while the loop starts
            warm_up = pool.submit(self.planner.warm_up)
            if self.process.is_alive():
                self.client = self.process.client
            else:
                self.client = self.process.start(timeout=START_TIMEOUT_S)
            try:
                warm_up.result()
            except BaseException:
                self.stop()
                raise

    def stop(self) -> None:
        self.client = None
        if self.owns_loop and self.process is not None:
            self.process.stop()

    @property
    def loop_settings(self):
        return None if self.process is None else self.process.settings

    @property
    def truth(self) -> str:
        """The truth model of the emulated rig: the loop's (a shared loop keeps its own), or
        the settings' before a loop exists."""
        s = self.loop_settings
        return self.settings.truth if s is None else s.truth

    def heartbeat_limit_s(self) -> float:
        """Oldest acceptable heartbeat: 100 ms, or three batch periods at a slow speed."""
        s = self.loop_settings
        period = s.period_s / s.speed if s is not None else 0.0
        return max(MAX_HEARTBEAT_AGE_S, 3.0 * period)


def _client(runtime: Runtime):
    client = runtime.client
    if client is None:
        raise ApiError(503, "unavailable", "the loop process is not running (the server is "
                                           "starting or shutting down); try again later")
    return client


async def loop_command(runtime: Runtime, command: Command) -> Reply:
    """Send one command (:mod:`server.protocol`) to the loop (in the thread pool); its
    applied reply or an ApiError."""
    client = _client(runtime)
    try:
        reply = await run_in_threadpool(client.request, command, COMMAND_TIMEOUT_S)
    except TimeoutError as err:
        raise ApiError(504, "timeout", f"the loop did not answer {command.name!r}: "
                                       f"{err}") from None
    except RuntimeError as err:
        raise ApiError(503, "unavailable", f"{err}; restart the server") from None
    if reply.ok:
        return reply
    status, kind = REPLY_STATUS.get(reply.kind, (500, "internal"))
    raise ApiError(status, kind, str(reply.error or f"{command.name} failed"))


async def loop_state(runtime: Runtime) -> LoopState:
    return (await loop_command(runtime, GetState())).result


# ----------------------------------------------------------------------------- app


def create_app(settings: Settings, *, loop=None, web_dir: Path | None = None,
               on_ready: Callable[[Runtime], None] | None = None) -> FastAPI:
    """The app of one server. ``loop``: share an already started
    :class:`server.loop.LoopProcess` instead of starting one (left running on
    shutdown). ``web_dir``: the dashboard's files (default ``web/``). ``on_ready``: called
    once everything has started."""
    runtime = Runtime(settings, loop)
    web = WEB_DIR if web_dir is None else Path(web_dir)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        try:
            await run_in_threadpool(runtime.start)
            await _start_telemetry(app, runtime)
            await run_in_threadpool(_start_viser, runtime)
        except Exception as err:
            runtime.startup_error = err
            await _stop_telemetry(runtime)
            await run_in_threadpool(runtime.stop)
            raise
        try:
            if on_ready is not None:
                on_ready(runtime)
            yield
        finally:
            await _stop_telemetry(runtime)
            await run_in_threadpool(_stop_viser, runtime)
            await run_in_threadpool(runtime.stop)

    app = FastAPI(title="flexrig", version="0.1.0", lifespan=lifespan,
                  description="Live estimation monitoring of a flexible parallel manipulator: "
                              "trajectories, controller, estimator and loop state. Lengths in "
                              "m, times in s. Every error body is {\"error\": {\"status\", "
                              "\"kind\", \"message\"}}.",
                  responses={422: {"model": ErrorReply}, 503: {"model": ErrorReply}})
    app.state.runtime = runtime
    _add_error_handlers(app)
    authorized = _token_dependency(settings)
    _add_api_routes(app, runtime, authorized)
    _add_dashboard(app, web)
    return app


def _token_dependency(settings: Settings) -> Callable:
    bearer = HTTPBearer(auto_error=False, description="required when the server is bound to "
                                                      "anything but localhost")
    expected = None if settings.token is None else settings.token.encode()

    def authorized(  # the FastAPI idiom for a security dependency
            credentials: HTTPAuthorizationCredentials | None = Depends(bearer)) -> None:  # noqa: B008
        if expected is None:
            return
        if credentials is None:
            raise ApiError(401, "unauthorized", "this server needs a token for changes: send "
                                                "the header 'Authorization: Bearer <token>' "
                                                "(printed at start)")
        if not secrets.compare_digest(credentials.credentials.encode(), expected):
            raise ApiError(401, "unauthorized", "wrong token: send 'Authorization: Bearer "
                                                "<token>' with the token printed at start")

    return authorized


def _add_api_routes(app: FastAPI, runtime: Runtime, authorized: Callable) -> None:
    settings = runtime.settings
    mutating = {"dependencies": [Depends(authorized)],
                "responses": {401: {"model": ErrorReply}, 409: {"model": ErrorReply}}}

    @app.post("/api/trajectories", response_model=TrajectoryReply, tags=["motion"], **mutating)
    async def start_trajectory(body: Annotated[TrajectoryRequest, Body()]) -> dict:
        """Plan and start (or queue) a line, circle or point-to-point motion. 422: invalid or
        infeasible (checked first); 409: the start is not the commanded pose (use
        "approach": true) or a motion runs (use "queue": true)."""
        planning = runtime.planning
        state = await loop_state(runtime)
        try:
            plan = await run_in_threadpool(runtime.planner.plan, body.spec(),
                                           state.tail_pose, approach=body.approach)
        except planning.TrajectoryRejected as err:
            reason = str(err).removeprefix("trajectory: ")
            raise ApiError(422, "rejected", f"invalid {body.type} trajectory: {reason}") from None
        except planning.PoseConflict as err:
            raise ApiError(409, "conflict", str(err)) from None
        reply = await loop_command(runtime, StartTrajectory(plan=plan, queue=body.queue))
        return applied(reply)

    @app.post("/api/stop", response_model=AppliedReply, tags=["motion"], **mutating)
    async def stop(body: Annotated[StopRequest | None, Body()] = None) -> dict:
        """Stop smoothly along the path, at rest after ``duration``; drops the queue."""
        kwargs = given_fields(body) if body is not None else {}
        reply = await loop_command(runtime, Stop(**kwargs))
        return applied(reply)

    @app.post("/api/home", response_model=TrajectoryReply, tags=["motion"], **mutating)
    async def home() -> dict:
        """Move to the home pose (0.40, 0.80) m; 409 while a motion runs."""
        planning = runtime.planning
        state = await loop_state(runtime)
        if state.mode == "running" or state.trajectory or state.queue:
            raise ApiError(409, "conflict", "a trajectory is running; wait until it ends or "
                                            "POST /api/stop first")
        try:
            plan = await run_in_threadpool(runtime.planner.plan_home, state.tail_pose)
        except planning.TrajectoryRejected as err:
            raise ApiError(422, "rejected", f"cannot go home: {err}") from None
        if plan is None:
            return {"k": state.k, "already_home": True, "trajectory": None}
        reply = await loop_command(runtime, StartTrajectory(plan=plan, queue=False))
        return applied(reply, already_home=False)

    @app.get("/api/state", response_model=StateReply, tags=["state"])
    async def get_state() -> dict:
        """Sample index, time, mode (idle/running/fault), trajectory and queue, controller,
        gains, estimator health and the loop statistics."""
        state = await loop_state(runtime)
        view = runtime.viser
        return _jsonable({**to_plain(state), "loop": _client(runtime).read_stats().as_dict(),
                          "view": None if view is None else view.exaggeration_state()})

    @app.get("/api/gains", response_model=GainsReply, tags=["controller"])
    async def get_gains() -> dict:
        return _jsonable(to_plain((await loop_command(runtime, GetGains())).result))

    @app.put("/api/gains", response_model=AppliedGainsReply, tags=["controller"], **mutating)
    async def put_gains(body: GainsUpdate) -> dict:
        """Set any subset of the gains and corners; bounds in the schema."""
        values = _require_some(body)
        reply = await loop_command(runtime, SetGains(**values))
        return applied(reply)

    @app.post("/api/controller", response_model=AppliedReply, tags=["controller"], **mutating)
    async def set_controller(body: ControllerUpdate) -> dict:
        """Switch the end-effector controller on or off (optionally change its mode; without
        one the current mode is kept: the service starts in paper+damping, switched off)."""
        reply = await loop_command(runtime, SetController(**given_fields(body)))
        return applied(reply)

    @app.put("/api/estimator", response_model=AppliedReply, tags=["estimator"], **mutating)
    async def put_estimator(body: EstimatorUpdate) -> dict:
        """Retune the estimator (any subset; the others keep their values)."""
        values = _require_some(body)
        reply = await loop_command(runtime, SetEstimator(**values))
        return applied(reply)

    @app.post("/api/estimator/reset", response_model=AppliedReply, tags=["estimator"],
              **mutating)
    async def reset_estimator() -> dict:
        """Re-initialise the estimator's DAE filter from the actuator filters' current
        estimates (valid in motion); the controller is switched off while the estimate
        re-converges (enable it again to acknowledge). ``how``: "reinitialised", or "at_rest"
        when the drive estimates were not finite (the whole estimator restarted at rest)."""
        reply = await loop_command(runtime, ResetEstimator())
        return applied(reply)

    @app.post("/api/faults", response_model=AppliedReply, tags=["faults"], **mutating)
    async def inject_fault(body: FaultRequest) -> dict:
        """Inject a fault into the emulated rig (docs/faults.md): the fields of ``flexrig
        simulate --fault``. Replies with every injected fault (``sample``: the first sample
        it acts on) and the estimator's detectors."""
        reply = await loop_command(runtime, InjectFault(**given_fields(body)))
        return applied(reply)

    @app.get("/api/faults", tags=["faults"])
    async def get_faults() -> dict:
        """The injected faults and the estimator's fault detectors (flags, latch, counts)."""
        return _jsonable(to_plain((await loop_command(runtime, GetFaults())).result))

    @app.delete("/api/faults", response_model=AppliedReply, tags=["faults"], **mutating)
    async def clear_faults() -> dict:
        """Remove every injected fault from the next sample on (``removed``: how many)."""
        reply = await loop_command(runtime, ClearFaults())
        return applied(reply)

    @app.post("/api/fault/clear", response_model=AppliedReply, tags=["controller"],
              **mutating)
    async def clear_fault() -> dict:
        """Clear a latched fault, so the controller can be switched on again."""
        reply = await loop_command(runtime, ClearFault())
        return applied(reply)

    @app.get("/api/health", response_model=HealthReply, tags=["state"],
             responses={503: {"model": HealthReply}})
    async def health() -> JSONResponse:
        """200 while the loop's heartbeat is fresh (at most 100 ms old), 503 otherwise."""
        body = _health(runtime)
        if body["ok"]:
            return JSONResponse(_jsonable(body))
        error = {"status": 503, "kind": "unavailable", "message": body["message"]}
        return JSONResponse(_jsonable({**body, "error": error}), status_code=503)

    @app.get("/api/config", response_model=ConfigReply, tags=["state"])
    async def config() -> dict:
        """What a client needs to know: 3D view port, token, telemetry channels, loop, the
        emulated rig's truth model (fixed at start: ``flexrig serve --truth``)."""
        from server.loop import BATCH, PERIOD_S
        from server.telemetry import SAMPLE_RATE_HZ, TELEMETRY_CHANNELS

        s = runtime.loop_settings
        loop = ({"speed": s.speed, "batch": s.batch, "period_s": s.period_s} if s is not None
                else {"speed": runtime.settings.speed, "batch": BATCH, "period_s": PERIOD_S})
        return {"viser_port": runtime.viser_port, "token_required": settings.token_required,
                "channels": list(TELEMETRY_CHANNELS), "sample_rate_hz": SAMPLE_RATE_HZ,
                "loop": loop, "gain_bounds": gain_bounds(), "truth": runtime.truth}

    @app.api_route("/api/{path:path}", methods=["GET", "POST", "PUT", "DELETE", "PATCH"],
                   include_in_schema=False)
    async def unknown_endpoint(path: str, request: Request) -> None:
        allowed = _methods_of(app, request.url.path)
        if allowed:
            hint = (f"; {fixed_at_start(runtime.truth)}" if path.rstrip("/") == "config"
                    else "")
            raise ApiError(405, "method_not_allowed",
                           f"{request.method} is not allowed on {request.url.path}; allowed: "
                           f"{', '.join(allowed)}{hint}",
                           headers={"Allow": ", ".join(allowed)})
        raise ApiError(404, "not_found", f"no endpoint {request.method} /api/{path}; the "
                                         f"endpoints are listed at /docs")


def _methods_of(app: FastAPI, path: str) -> list[str]:
    """The methods the API's routes (not the catch-all) accept on ``path``."""
    methods: set[str] = set()
    for route in app.router.routes:
        if isinstance(route, APIRoute) and "{path:path}" not in route.path \
                and route.path_regex.match(path):
            methods |= set(route.methods or ())
    return sorted(methods - {"HEAD"})


def fixed_at_start(truth: str) -> str:
    """Why the truth model cannot be changed through the API, and how to change it."""
    from server.settings import TRUTH_MODELS

    other = next((t for t in TRUTH_MODELS if t != truth), truth)
    return (f"the truth model is fixed when the service starts (this one runs {truth!r}); "
            f"changing it is a restart: flexrig serve --truth {other} (or FLEXRIG_TRUTH={other}"
            f"; allowed: {', '.join(TRUTH_MODELS)})")


def applied(reply: Reply, **extra: Any) -> dict:
    """The body of an applied command: ``k`` (the sample it took effect at) and its result."""
    return _jsonable({"k": reply.k, **extra, **(to_plain(reply.result) or {})})


def _require_some(body) -> dict:
    values = given_fields(body)
    if not values:
        names = ", ".join(allowed_fields(type(body)))
        raise ApiError(422, "validation", f"nothing to change: give at least one of {names}")
    return values


def _health(runtime: Runtime) -> dict:
    limit = runtime.heartbeat_limit_s()
    base = {"max_heartbeat_age_s": limit}
    client = runtime.client
    process = runtime.process
    if client is None or process is None or not process.is_alive():
        return {**base, "ok": False, "heartbeat_age_s": None, "loop_state": "stopped",
                "message": "the loop process is not running"}
    stats = client.read_stats()
    age, state = stats.heartbeat_age_s, stats.state
    if state != "running":
        return {**base, "ok": False, "heartbeat_age_s": age, "loop_state": state,
                "message": f"the loop is {state}, not running"}
    if age is None:
        return {**base, "ok": False, "heartbeat_age_s": age, "loop_state": state,
                "message": "the loop has not published a heartbeat: the loop is stalled"}
    if not age <= limit:
        return {**base, "ok": False, "heartbeat_age_s": age, "loop_state": state,
                "message": f"the loop's heartbeat is {age * 1e3:.0f} ms old (at most "
                           f"{limit * 1e3:.0f} ms allowed): the loop is stalled"}
    return {**base, "ok": True, "heartbeat_age_s": age, "loop_state": state,
            "message": "the loop is running"}


def _add_dashboard(app: FastAPI, web: Path) -> None:
    """``web/`` at ``/`` (mounted last, after /api, /docs and /ws)."""

    @app.get("/", include_in_schema=False, response_model=None)
    async def index() -> FileResponse | HTMLResponse:
        page = web / "index.html"
        if page.is_file():
            return FileResponse(page)
        return HTMLResponse(NOT_BUILT_HTML)

    if web.is_dir():
        app.mount("/", StaticFiles(directory=web, html=True), name="web")


def _keep_dashboard_last(app: FastAPI) -> None:
    """Move the ``/`` mount behind routes added after it (it matches every path)."""
    routes = app.router.routes
    mounts = [r for r in routes if getattr(r, "name", None) == "web"]
    for r in mounts:
        routes.remove(r)
        routes.append(r)


# ----------------------------------------------------------------------------- telemetry, 3D view


async def _start_telemetry(app: FastAPI, runtime: Runtime) -> None:
    """The telemetry WebSocket at /ws/telemetry (:mod:`server.ws`)."""
    from server import ws

    runtime.hub = ws.TelemetryHub(runtime.client)
    await runtime.hub.start()
    if not getattr(app.state, "telemetry_route_added", False):
        ws.add_telemetry_route(app, runtime.hub, token=runtime.settings.token,
                               check_origin=True)
        app.state.telemetry_route_added = True
        _keep_dashboard_last(app)


async def _stop_telemetry(runtime: Runtime) -> None:
    hub, runtime.hub = runtime.hub, None
    if hub is not None:
        await hub.stop()


def _start_viser(runtime: Runtime) -> None:
    """The 3D view (:mod:`server.viser_view`) on ``settings.viser_port`` (0: disabled)."""
    settings = runtime.settings
    if not settings.viser_enabled:
        return
    from server.viser_view import ViserView

    view = ViserView(runtime.client, runtime.config, host=settings.host,
                     port=settings.viser_port)
    view.start()  # PortUnavailableError when viser did not get exactly that port
    runtime.viser, runtime.viser_port = view, view.port


def _stop_viser(runtime: Runtime) -> None:
    view, runtime.viser = runtime.viser, None
    if view is not None:
        view.stop()
    runtime.viser_port = None


# ----------------------------------------------------------------------------- errors


def _add_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def api_error(request: Request, exc: ApiError) -> JSONResponse:
        return error_response(exc.status, exc.kind, exc.message, headers=exc.headers,
                              **exc.extra)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [_field_error(e, request) for e in exc.errors()]
        lines = "; ".join(f"{e['field']}: {e['message']}" if e["field"] else e["message"]
                          for e in errors)
        return error_response(422, "validation", f"invalid request: {lines}", errors=errors)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 404:
            message = f"nothing at {request.url.path}; the API is under /api (see /docs)"
            return error_response(404, "not_found", message)
        if exc.status_code == 405:
            message = (f"{request.method} is not allowed on {request.url.path}"
                       + (f"; allowed: {exc.headers['Allow']}"
                          if exc.headers and "Allow" in exc.headers else ""))
            return error_response(405, "method_not_allowed", message, headers=exc.headers)
        return error_response(exc.status_code, "error", str(exc.detail), headers=exc.headers)

    @app.exception_handler(Exception)
    async def internal_error(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error in %s %s", request.method, request.url.path)
        return error_response(500, "internal", f"internal error: {type(exc).__name__}: {exc}")


def error_response(status: int, kind: str, message: str, *, headers=None,
                   **extra: Any) -> JSONResponse:
    body = {"status": status, "kind": kind, "message": message, **extra}
    if status == 401:
        headers = {**(headers or {}), "WWW-Authenticate": "Bearer"}
    return JSONResponse(_jsonable({"error": body}), status_code=status, headers=headers)


def _field_error(error: dict, request: Request) -> dict:
    """One pydantic error as {"field", "message"}: readable, with the allowed values."""
    loc = list(error.get("loc", ()))
    if loc and loc[0] == "body":
        loc = loc[1:]
    tag = loc[0] if loc and loc[0] in TRAJECTORY_MODELS else None
    if tag is not None:
        loc = loc[1:]
    kind, msg = error.get("type", ""), str(error.get("msg", ""))
    given = error.get("input")
    if kind == "missing" and loc and isinstance(loc[-1], int):  # a point with one number
        return {"field": _path(loc[:-1]), "message": "expected [x, y]: two numbers in m"}
    field = _path(loc)
    if kind == "extra_forbidden" and loc == ["truth"]:  # no request changes the rig's truth
        return {"field": field, "message": fixed_at_start(_runtime_truth(request))}
    if kind == "extra_forbidden":
        model = TRAJECTORY_MODELS.get(tag) if tag else _body_model(request)
        allowed = f"; allowed: {', '.join(allowed_fields(model))}" if model else ""
        return {"field": field, "message": f"unknown field{allowed}"}
    if kind == "missing":
        return {"field": field, "message": "required" if field else
                "a JSON body is required (see /docs)"}
    if kind == "json_invalid":
        detail = (error.get("ctx") or {}).get("error", "")
        return {"field": "", "message": f"the body is not valid JSON ({detail})"}
    if kind.startswith("union_tag") or (kind == "model_attributes_type" and not field):
        return {"field": field or "type", "message": _tag_message(kind, given)}
    if kind == "model_attributes_type" or kind == "dict_type":
        return {"field": field, "message": "expected a JSON object"}
    if kind == "value_error":  # a validator's own message (it names the value)
        return {"field": field, "message": msg.removeprefix("Value error, ")}
    allowed = ""
    if kind in _NUMBER_ERRORS and tag is None and len(loc) == 1:  # a top-level number: what
        info = getattr(_body_model(request), "model_fields", {}).get(loc[0])  # it is, its range
        if info is not None and info.description:
            allowed = f" ({field}: {info.description})"
    return {"field": field, "message": f"{msg}, got {_short(given)}{allowed}"}


_NUMBER_ERRORS = {"greater_than", "greater_than_equal", "less_than", "less_than_equal",
                  "float_type", "float_parsing", "finite_number"}


def _path(loc: list) -> str:
    """``["waypoints", 1, 0]`` -> ``waypoints[1][0]``."""
    text = ""
    for part in loc:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else str(part))
    return text


def _tag_message(kind: str, given: Any) -> str:
    types = ", ".join(repr(t) for t in TRAJECTORY_MODELS)
    if kind == "union_tag_not_found":
        return f"\"type\" is required: one of {types}"
    if kind == "union_tag_invalid":
        tag = given.get("type") if isinstance(given, dict) else given
        return f"unknown trajectory type {_short(tag)}; allowed: {types}"
    return f"expected a JSON object with \"type\": one of {types}"


BODY_MODELS = {"/api/stop": StopRequest, "/api/gains": GainsUpdate, "/api/faults": FaultRequest,
               "/api/controller": ControllerUpdate, "/api/estimator": EstimatorUpdate}


def _runtime_truth(request: Request) -> str:
    runtime = getattr(request.app.state, "runtime", None)
    return runtime.truth if runtime is not None else Settings().truth


def _body_model(request: Request):
    route = request.scope.get("route")
    return BODY_MODELS.get(getattr(route, "path", None))


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


