"""The dashboard's web server: a Starlette app on uvicorn that serves the page, its vendored assets
and the Board as JSON, which the page polls once a second.

  GET /                          the index of runs (live on the bus and in --runs DIR): filter, select
  GET /runs/<run>                one run's page (a stable URL: it waits for a run not seen yet)
  GET /compare?runs=A,B,...      two or more runs overlaid on the same axes
  GET /static/...                dashboard.js, dashboard.css, uPlot (vendored: no network at run time)
  GET /api/runs                  every run in brief (state, task, algorithm, best in-run bound,
                                 certificate yes/no, latest row, version), the bus's state
  GET /api/runs/<run>?since=I&epoch=E
                                 a run's summary and its rows from iteration I on (all of them when E
                                 is not the run's epoch: an iteration shown before was replaced)
  GET /api/runs/<run>/progress   the run's progress records as received (= its progress.jsonl)
  POST /api/runs/<run>/stop      ask a live run to stop at its next iteration boundary (the stop
                                 button; body {"reason": str}, optional): 200 with the run's status,
                                 403 when refused (on the secure profile only the operator identity
                                 may: deploy/zenoh/operator-secure.json5), 409 for a run not live
"""
from __future__ import annotations

import json
import socket
import threading
from pathlib import Path
from typing import Callable
from urllib.parse import urlsplit

import uvicorn
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, RedirectResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from protocol import keys

from .feed import BusFeed, DirFeed
from .model import Board

STATIC = Path(__file__).with_name("static")
DEFAULT_LISTEN = "127.0.0.1:8050"


def parse_listen(text: str) -> tuple[str, int]:
    """'127.0.0.1:8050', 'http://0.0.0.0:8050', '[::1]:8050' or ':8050' (loopback) -> (host, port)."""
    parts = urlsplit(text if "//" in text else f"//{text}")
    if parts.scheme not in ("", "http") or parts.path not in ("", "/") or parts.query:
        raise ValueError(f"--listen {text!r}: give HOST:PORT or http://HOST:PORT (the page is plain http)")
    try:
        port = parts.port
    except ValueError:
        port = None
    if port is None:
        raise ValueError(f"--listen {text!r}: no port (e.g. {DEFAULT_LISTEN})")
    return parts.hostname or "127.0.0.1", port


MAX_STOP_BODY = 4096  # bytes of a stop request's body (a reason of at most 512 characters)


def make_app(board: Board, request_stop: Callable[[str, str], dict] | None = None) -> Starlette:
    """The pages and JSON of `board`; request_stop(run, reason) asks a run to stop (None: refused)."""
    def overview(request: Request) -> JSONResponse:
        return JSONResponse(board.overview(), headers={"Cache-Control": "no-store"})

    def run_detail(request: Request) -> JSONResponse:
        try:
            since = int(request.query_params.get("since", 0))
            epoch = int(request.query_params["epoch"]) if "epoch" in request.query_params else None
        except ValueError:
            return JSONResponse({"error": "since and epoch are integers"}, status_code=400)
        found = board.detail(request.path_params["run"], since, epoch)
        if found is None:
            return JSONResponse({"error": f"no run {request.path_params['run']!r}"}, status_code=404)
        return JSONResponse(found, headers={"Cache-Control": "no-store"})

    def run_progress(request: Request) -> JSONResponse:
        found = board.progress(request.path_params["run"])
        if found is None:
            return JSONResponse({"error": f"no run {request.path_params['run']!r}"}, status_code=404)
        return JSONResponse(found, headers={"Cache-Control": "no-store"})

    async def run_stop(request: Request) -> JSONResponse:
        from ..control import StopRefused

        run = request.path_params["run"]
        body = await request.body()
        try:
            keys.check_id(run, "run id")
            reason = json.loads(body or b"{}").get("reason", "") if len(body) <= MAX_STOP_BODY else None
            if not isinstance(reason, str) or len(reason) > 512:
                raise ValueError("the body is {\"reason\": a text of at most 512 characters}")
        except (ValueError, AttributeError) as e:
            return JSONResponse({"error": str(e)}, status_code=400)
        found = board.detail(run, 0, None)
        if found is None or found["summary"]["state"] != "running":
            state = found["summary"]["state_text"] if found else "not seen"
            return JSONResponse({"error": f"run {run!r} is not live ({state}): there is nothing to stop"}, status_code=409)
        if request_stop is None:
            return JSONResponse({"error": "this dashboard has no bus session to send a stop request on"}, status_code=403)
        try:
            status = await run_in_threadpool(request_stop, run, reason)
        except StopRefused as e:
            return JSONResponse({"error": str(e), "refused": True}, status_code=403)
        except Exception as e:  # the session closing meanwhile, and the like: said, never a crash
            return JSONResponse({"error": f"the stop request failed: {e}"}, status_code=500)
        return JSONResponse({"ok": True, "stop_requested": status.get("stop_requested"), "state": status.get("state")},
                            headers={"Cache-Control": "no-store"})

    def page(request: Request) -> FileResponse:
        # One page for every view: its script reads the path (/, /runs/<run>, /compare).
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    def run_page(request: Request) -> FileResponse | JSONResponse:
        try:
            keys.check_id(request.path_params["run"], "run id")
        except ValueError as e:
            return JSONResponse({"error": str(e)}, status_code=404)
        return page(request)

    return Starlette(routes=[
        Route("/", page),
        Route("/runs", lambda request: RedirectResponse("/")),
        Route("/runs/{run}", run_page),
        Route("/compare", page),
        Route("/api/runs", overview),
        Route("/api/runs/{run}", run_detail),
        Route("/api/runs/{run}/progress", run_progress),
        Route("/api/runs/{run}/stop", run_stop, methods=["POST"]),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ])


def serve(listen: str, connect: list[str], zenoh_config: str | None, runs_dir: str | Path | None, *,
          on_ready: Callable[[str], None] = print, stop: threading.Event | None = None, stop_by: str = "dashboard") -> None:
    """Serve the dashboard until Ctrl-C, SIGTERM (uvicorn's handlers) or `stop` is set.

    The address is bound before anything else, so a port in use fails at once (OSError); so do a
    bad --zenoh-config (ValueError, FileNotFoundError) and a missing --runs directory."""
    host, port = parse_listen(listen)
    board = Board()
    bus_feed = BusFeed(board, connect, zenoh_config, stop_by=stop_by)
    dir_feed = DirFeed(board, runs_dir) if runs_dir is not None else None
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
        sock.listen(128)  # connections queue from now on, before uvicorn's loop runs
    except OSError as e:
        sock.close()
        raise OSError(f"cannot listen on {host}:{port} ({e.strerror or e}); choose another with --listen HOST:PORT") from None
    server = uvicorn.Server(uvicorn.Config(make_app(board, bus_feed.request_stop), log_level="warning", lifespan="off",
                                           timeout_graceful_shutdown=2))
    bus_feed.start()
    if dir_feed is not None:
        dir_feed.start()
    if stop is not None:
        threading.Thread(target=lambda: (stop.wait(), setattr(server, "should_exit", True)), daemon=True).start()
    bound = sock.getsockname()
    shown = f"[{bound[0]}]" if family == socket.AF_INET6 else bound[0]
    on_ready(f"http://{shown}:{bound[1]}/")
    try:
        server.run(sockets=[sock])
    finally:
        sock.close()
        bus_feed.close()
        if dir_feed is not None:
            dir_feed.close()
