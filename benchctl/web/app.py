"""``benchctl serve``'s web app (Starlette): the operator's page and the JSON API.

API (JSON; every route needs ``Authorization: Bearer TOKEN`` or ``?token=TOKEN`` when the server has a token):

- ``GET  /api/station``: station id, simulated or not, the current run's id (or null)
- ``GET  /api/procedures``: the procedures offered (path, name, mountings, bench_time_s)
- ``GET  /api/runs``: the station's recent runs, newest first
- ``POST /api/runs`` ``{"procedure": PATH, "dut": SERIAL, "operator": NAME}``: 201 ``{"id": ...}``; 409 while
  another run is going (one run at a time per station), 400 for a bad procedure
- ``GET  /api/runs/{id}``: status (running, waiting, complete, aborted, failed), prompt, mounting, step, progress,
  verdict, checks, table (as the run left it); ``?live=1`` adds the last 30 s of signals and the prompt's drawing
- ``POST /api/runs/{id}/confirm`` [``{"answer": "yes"|"abort"|"continue"}``]: answers the open prompt; 409 when
  none is open
- ``POST /api/runs/{id}/abort``: the safe path of Ctrl-C (table to rest, disabled, run aborted, resumable)
- ``GET  /api/runs/{id}/events``: the journal's events as server-sent events, from the first; ``?state=1`` adds
  ``event: state`` messages (the page's live view); ``event: end`` when the run has ended
- ``GET  /runs/{id}/report.html``: the run's report (and its ``calibration*.yaml``)
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
from pathlib import Path

import yaml
from starlette.applications import Starlette
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from benchctl.web.service import StationBusy, StationService

STATIC = Path(__file__).with_name("static")
STREAM_PERIOD_S = 0.2  # s between two looks at a run for its event stream
RUN_FILES = ("report.html",)


class TokenMiddleware:
    """Every request but the static assets must carry the token (header or query) when one is set."""

    def __init__(self, app, token: str | None):
        self.app, self.token = app, token

    async def __call__(self, scope, receive, send):
        if self.token and scope["type"] == "http" and not scope["path"].startswith("/static/"):
            request = Request(scope)
            given = request.query_params.get("token") or ""
            auth = request.headers.get("authorization", "")
            if auth.lower().startswith("bearer "):
                given = auth[7:].strip()
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                response = JSONResponse({"error": "a token is needed: Authorization: Bearer TOKEN or ?token=TOKEN"},
                                        status_code=401)
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


def create_app(service: StationService, token: str | None = None) -> Starlette:
    def run_or_none(run_id: str):
        return service.runs.get(run_id)

    async def index(request: Request):
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    async def station(request: Request):
        cfg = service.config
        return JSONResponse({"id": cfg.id, "simulated": cfg.simulated is not None,
                             "current": service.current.id if service.busy() else None,
                             "last": service.current.id if service.current else None})

    async def procedures(request: Request):
        return JSONResponse(await asyncio.to_thread(service.procedures))

    async def list_runs(request: Request):
        return JSONResponse(await asyncio.to_thread(service.recent))

    async def start_run(request: Request):
        try:
            body = await request.json()
        except (ValueError, UnicodeDecodeError):
            return _error(400, "expected a JSON object {\"procedure\": PATH, \"dut\": SERIAL, \"operator\": NAME}")
        if not isinstance(body, dict) or not isinstance(body.get("procedure"), str):
            return _error(400, "procedure: expected the path of a procedure file (a string)")
        for key in ("dut", "operator"):
            if body.get(key) is not None and not isinstance(body[key], str):
                return _error(400, f"{key}: expected a string")
        if service.busy():  # before loading the procedure: a second start is refused whatever it asks
            return _error(409, f"the station is running {service.current.id}; one run at a time")
        try:
            run = await asyncio.to_thread(service.start, body["procedure"], (body.get("dut") or "").strip(),
                                          (body.get("operator") or "").strip())
        except StationBusy as exc:
            return _error(409, str(exc))
        except ValueError as exc:
            return _error(400, str(exc))
        return JSONResponse({"id": run.id}, status_code=201)

    async def get_run(request: Request):
        run_id = request.path_params["run_id"]
        run = run_or_none(run_id)
        if run is not None:
            return JSONResponse(run.state(live=request.query_params.get("live") == "1"))
        run_dir = service.run_dir_of(run_id)
        if run_dir is None:
            return _error(404, f"no run {run_id!r}")
        meta = yaml.safe_load((run_dir / "run.yaml").read_text(encoding="utf-8")) or {}
        result = meta.get("result") or {}
        return JSONResponse({"id": run_id, "status": {"complete": "complete"}.get(meta.get("status"), "aborted"),
                             "prompt": None, "mounting": None, "step": None, "progress": meta.get("progress"),
                             "verdict": result.get("verdict"), "checks": result.get("checks", []),
                             "message": meta.get("abort_reason", ""),
                             "report": f"/runs/{run_id}/report.html" if (run_dir / "report.html").exists() else None})

    async def confirm(request: Request):
        run = run_or_none(request.path_params["run_id"])
        if run is None:
            return _error(404, f"no run {request.path_params['run_id']!r} on this server")
        answer = None
        if await request.body():
            try:
                body = await request.json()
            except ValueError:
                return _error(400, "expected a JSON object {\"answer\": ...} or no body")
            answer = body.get("answer") if isinstance(body, dict) else None
        try:
            return JSONResponse(run.confirm(answer))
        except LookupError as exc:
            return _error(409, f"{exc}: the run is {run.public_status()}")
        except ValueError as exc:
            return _error(400, str(exc))

    async def abort(request: Request):
        run = run_or_none(request.path_params["run_id"])
        if run is None:
            return _error(404, f"no run {request.path_params['run_id']!r} on this server")
        if run.status != "running":
            return _error(409, f"the run has ended ({run.status})")
        run.abort()
        return JSONResponse({"id": run.id, "abort": "requested"}, status_code=202)

    async def events(request: Request):
        run_id = request.path_params["run_id"]
        run = run_or_none(run_id)
        with_state = request.query_params.get("state") == "1"
        if run is None:
            run_dir = service.run_dir_of(run_id)
            if run_dir is None:
                return _error(404, f"no run {run_id!r}")
            lines = (run_dir / "journal.jsonl").read_text(encoding="utf-8").splitlines()
            body = "".join(f"data: {line}\n\n" for line in lines if line.strip()) + "event: end\ndata: {}\n\n"
            return Response(body, media_type="text/event-stream")

        async def stream():
            sent, version = 0, -1
            while True:
                new = run.events[sent:]
                for entry in new:
                    yield f"data: {json.dumps(entry, default=str)}\n\n"
                sent += len(new)
                ended = run.status != "running"
                if with_state and run.version != version:
                    version = run.version
                    yield f"event: state\ndata: {json.dumps(run.state(live=True), default=str)}\n\n"
                if ended and sent == len(run.events):
                    yield "event: end\ndata: {}\n\n"
                    return
                if await request.is_disconnected():
                    return
                await asyncio.sleep(STREAM_PERIOD_S)

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})

    async def run_file(request: Request):
        run_dir = service.run_dir_of(request.path_params["run_id"])
        name = request.path_params["name"]
        allowed = name in RUN_FILES or (name.startswith("calibration") and name.endswith((".yaml", ".html"))
                                        and "/" not in name)
        if run_dir is None or not allowed or not (run_dir / name).is_file():
            return _error(404, "no such file of that run")
        return FileResponse(run_dir / name)

    @contextlib.asynccontextmanager
    async def lifespan(app):
        yield
        await asyncio.to_thread(service.shutdown)  # a run still going ends on its safe path

    routes = [
        Route("/", index),
        Route("/api/station", station),
        Route("/api/procedures", procedures),
        Route("/api/runs", list_runs, methods=["GET"]),
        Route("/api/runs", start_run, methods=["POST"]),
        Route("/api/runs/{run_id}", get_run),
        Route("/api/runs/{run_id}/confirm", confirm, methods=["POST"]),
        Route("/api/runs/{run_id}/abort", abort, methods=["POST"]),
        Route("/api/runs/{run_id}/events", events),
        Route("/runs/{run_id}/{name}", run_file),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]
    return Starlette(routes=routes, middleware=[Middleware(TokenMiddleware, token=token)], lifespan=lifespan)


LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")


def check_binding(host: str, allow_remote: bool, token: str | None) -> None:
    """The rule: loopback by default; any other address needs --allow-remote and a token of 16+ characters."""
    if host in LOCAL_HOSTS:
        return
    if not allow_remote:
        raise ValueError(f"--host {host} would serve the station beyond this machine; add --allow-remote and "
                         "a --token (or BENCHCTL_TOKEN) to do so")
    if not token or len(token) < 16:
        raise ValueError(f"--host {host} with --allow-remote needs --token TOKEN (or BENCHCTL_TOKEN) of at least "
                         "16 characters; every request must then carry it")
