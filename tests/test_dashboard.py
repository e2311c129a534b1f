"""`props-coord dashboard`: its data model, and the page in a real browser on real runs.

The browser tests share one `props-coord dashboard` (the Scene) with --runs (a run that finished
before it, and one SIGKILLed mid-run) and --connect (the router of a run that starts after it), open
its pages in Debian's headless Chromium driven over the DevTools protocol (a pipe: no websocket
client, no browser download), and read what each page drew (window.PROPS_DASHBOARD; each chart's
data-points, data-legend and data-xticks; the legend uPlot shows): the index, a run's page at
/runs/<run> while iterations arrive, the overlay at /compare?runs=A,B, the killed run's page; then
every number of the two finished runs is held to their progress.jsonl. The secure test follows a
run through router-secure.json5 with the observer's profile.

Screenshots are written to the tests' temporary directory (dashboard.png: a live run's page,
dashboard-index.png, dashboard-compare.png, dashboard-killed.png); with PROPS_UPDATE_SCREENSHOT=1
the first three also to docs/ (the README's pictures).
"""
from __future__ import annotations

import base64
import fcntl
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
import uuid
from pathlib import Path

import pytest

from helpers import free_port

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def _have_extra() -> bool:
    try:
        import starlette  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError:
        return False
    return True


def require_extra() -> None:
    """Skip without the dashboard extra; in CI (env CI set) fail instead: CI must install it."""
    if not _have_extra():
        why = "the dashboard extra is not installed: pip install -e '.[dashboard]'"
        pytest.fail(why) if os.environ.get("CI") else pytest.skip(why)


def require_chromium() -> None:
    if chromium() is None:
        why = "chromium is not installed: apt-get install -y chromium (Debian's package)"
        pytest.fail(why) if os.environ.get("CI") else pytest.skip(why)


# ---- the data model: no bus, no browser ------------------------------------------------------------


def progress(it: int, cost_bound, collision_bound=0.5, *, elapsed=None, reason=None, b=50.0, factor=None, **extra) -> dict:
    return {
        "schema": "props.progress/1", "run": "r1", "iteration": it, "time": 1000.0 + it, "algorithm": "props", "task": "quadratic",
        "M": 20, "L": 2, "delta": 0.05, "b": b, "cost": {"mean": 10.0 - it / 10, "std": 1.0, "min": 0.0, "max": 20.0},
        "collision_rate": 0.1, "bound": {"cost": cost_bound, "cost_alpha": 0.01, "collision": collision_bound, "collision_alpha": 0.5,
                                         "undefined_reason": reason},
        "predicted_bound": None, "policy": {"mu": [0.0, 1.0], "factor": factor or [1.0, 2.0], "gain_names": ["a", "b"]},
        "workers": 2, "tokens": 2, "audited": 1, "quarantined": [], "rollouts_per_s": 40.0, "batch_wall_s": 0.5,
        "elapsed_s": float(it + 1) if elapsed is None else elapsed, "rejected": {}, "leases": {"issued": 3}, **extra,
    }


def test_eta_shows_the_nearer_rule_and_says_which():
    from coordinator.dashboard.model import eta, row_of

    # The bound falls by 1 an iteration from 30 to 21; one iteration takes 1 s (elapsed_s).
    rows = [row_of(progress(i, 30.0 - i)) for i in range(10)]
    by_bound = eta(rows, {"bound_threshold": 15.0, "max_iterations": 100})
    assert (by_bound["by"], by_bound["iterations"]) == ("bound_threshold", 6)  # 21 -> 15 at -1/iteration
    assert by_bound["seconds"] == pytest.approx(6.0)
    by_limit = eta(rows, {"bound_threshold": 15.0, "max_iterations": 12})
    assert (by_limit["by"], by_limit["iterations"], by_limit["seconds"]) == ("max_iterations", 2, pytest.approx(2.0))
    flat = [row_of(progress(i, 30.0)) for i in range(10)]  # not going down: only the limit can say
    assert eta(flat, {"bound_threshold": 15.0, "max_iterations": 12})["by"] == "max_iterations"
    assert eta(flat, {"bound_threshold": 15.0, "max_iterations": None})["iterations"] is None


def test_rows_keep_undefined_bounds_undefined_and_sigma_of_a_full_factor():
    from coordinator.dashboard.model import row_of

    row = row_of(progress(3, None, None, reason="alpha outside its domain", factor=[[3.0, 0.0], [4.0, 3.0]]))
    assert row["bound_cost"] is None and row["bound_collision"] is None
    assert row["undefined_reason"] == "alpha outside its domain"
    assert row["sigma"] == [3.0, 5.0]  # the row norms of the Cholesky factor: sqrt(diag(F F^T))


def test_board_replaces_a_recomputed_iteration_and_counts_a_strangers_bytes():
    from coordinator.dashboard.model import Board

    board = Board()
    for it in range(3):
        board.add_record(json.dumps(progress(it, 20.0)).encode(), "props/r1/progress")
    first = board.detail("r1", 0, None)
    epoch = first["summary"]["epoch"]
    assert [r["it"] for r in first["rows"]] == [0, 1, 2] and first["full"]
    assert [r["it"] for r in board.detail("r1", 2, epoch)["rows"]] == [2]  # incremental
    again = progress(1, 19.0)
    again["time"] += 50  # a resumed run computed iteration 1 again, later
    board.add_record(json.dumps(again).encode(), "props/r1/progress")
    d = board.detail("r1", 3, epoch)
    assert d["full"] and d["rows"][1]["bound_cost"] == 19.0  # the page's copy is stale: all rows again
    board.add_record(b"\xff not json", "props/r1/progress")
    board.add_record(json.dumps(progress(4, 1.0) | {"run": "other"}).encode(), "props/r1/progress")  # wrong key
    board.add_record(json.dumps({"schema": "props.progress/1", "run": "r1", "iteration": 9}).encode(), "props/r1/progress")
    assert board.unreadable == 3
    assert [r["iteration"] for r in board.progress("r1")] == [0, 1, 2]


def test_run_directory_lines_are_read_as_they_are_appended(tmp_path):
    from coordinator.dashboard.feed import DirFeed
    from coordinator.dashboard.model import Board

    run = tmp_path / "runs" / "r1"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"config": {"run_id": "r1", "max_iterations": 5, "bound_threshold": 2.0}}))
    lines = [json.dumps(progress(i, 20.0)) for i in range(3)]
    (run / "progress.jsonl").write_text(lines[0] + "\n" + lines[1] + "\n" + lines[2][:40])  # the last one still being written
    board = Board()
    feed = DirFeed(board, tmp_path / "runs")
    feed.scan()
    assert [r["iteration"] for r in board.progress("r1")] == [0, 1]
    with open(run / "progress.jsonl", "a") as f:
        f.write(lines[2][40:] + "\n")
    feed.scan()
    summary = board.detail("r1")["summary"]
    assert [r["iteration"] for r in board.progress("r1")] == [0, 1, 2]
    assert summary["state"] == "stopped" and summary["thresholds"]["max_iterations"] == 5
    (run / "final_policy.json").write_text(json.dumps({"stopped_by": {"bound_threshold": False, "max_iterations": True}}))
    feed.scan()
    assert board.overview()["runs"][0]["state_text"] == "finished (max_iterations)"


def test_a_run_whose_coordinator_is_gone_has_no_eta_and_no_live_workers(tmp_path):
    from coordinator.dashboard.feed import DirFeed
    from coordinator.dashboard.model import SILENT_S, Board
    from protocol import records

    # On disk, killed after iteration 6 of 20: no final_policy.json, and not on the bus.
    run = tmp_path / "runs" / "r1"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"config": {"run_id": "r1", "max_iterations": 20, "bound_threshold": 2.0}}))
    (run / "progress.jsonl").write_text("".join(json.dumps(progress(i, 30.0 - i)) + "\n" for i in range(7)))
    board = Board()
    board.set_bus("connected", "connected to tcp/127.0.0.1:7447")
    DirFeed(board, tmp_path / "runs").scan()
    gone = board.detail("r1")["summary"]
    assert (gone["state"], gone["eta"], gone["workers_now"], gone["collected"]) == ("stopped", None, None, None)
    assert gone["state_text"].startswith("coordinator gone after iteration 6: not on the bus and not finished")
    assert f"props-coord start --resume {run}" in gone["state_text"]
    board.set_bus("lost", "the router went away")  # the dashboard cannot tell "gone" from "on a bus it does not reach"
    unseen = board.detail("r1")["summary"]
    assert unseen["state_text"].startswith("coordinator not seen after iteration 6: not finished, and the dashboard reaches no bus")
    assert unseen["eta"] is None
    board.set_bus("connected", "connected to tcp/127.0.0.1:7447")
    # On the bus: running while its status answers (with an ETA and its workers), gone once it is silent.
    status = records.encode_record(records.STATUS, "r2", 3, {"state": "collect", "collected": 5, "workers": ["w1"],
                                                             "config": {"run_id": "r2", "M": 20, "max_iterations": 20}})
    for it in range(3):
        board.add_record(json.dumps(progress(it, 30.0 - it) | {"run": "r2"}).encode(), "props/r2/progress")
    board.add_status(status)
    live = board.detail("r2")["summary"]
    assert live["state"] == "running" and live["eta"]["iterations"] == 17 and live["workers_now"] == ["w1"]
    board.add_status(status, now=time.monotonic() - SILENT_S - 5)  # its last answer, long ago
    away = board.detail("r2")["summary"]
    assert (away["state"], away["eta"], away["workers_now"], away["collected"]) == ("away", None, None, None)
    assert away["state_text"].startswith("coordinator gone: no status reply for")
    assert {r["run"]: r["state"] for r in board.overview()["runs"]} == {"r1": "stopped", "r2": "away"}


def test_the_index_brief_has_the_best_in_run_bound_and_whether_a_certificate_came():
    from coordinator.dashboard.model import Board

    board = Board()
    bounds = [(60.0, 1.2), (30.0, 0.7), (None, None), (25.0, 0.9), (25.0, 0.4), (40.0, 0.8)]
    for it, (cost, collision) in enumerate(bounds):
        board.add_record(json.dumps(progress(it, cost, collision)).encode(), "props/r1/progress")
    brief = board.overview()["runs"][0]
    assert {k: brief[k] for k in ("run", "task", "algorithm", "M", "b", "iterations", "certified")} == {
        "run": "r1", "task": "quadratic", "algorithm": "props", "M": 20, "b": 50.0, "iterations": 6, "certified": False}
    # The lowest defined bound, at its first iteration; undefined ones are skipped, never taken for 0.
    assert brief["best"] == {"bound_cost": {"value": 25.0, "it": 3}, "bound_collision": {"value": 0.4, "it": 4}}
    assert brief["latest"]["it"] == 5 and brief["last_time"] == 1005.0
    again = progress(3, 20.0)
    again["time"] += 50  # a resume recomputed iteration 3
    board.add_record(json.dumps(again).encode(), "props/r1/progress")
    board.add_record(json.dumps({"schema": "props.event/1", "run": "r1", "iteration": 5, "time": 1100.0, "event": "certified",
                                 "detail": {"certificate": {"delta": 0.05, "targets": []}}}).encode(), "props/r1/events")
    brief = board.overview()["runs"][0]
    assert brief["best"]["bound_cost"] == {"value": 20.0, "it": 3} and brief["certified"] is True
    undefined = Board()
    undefined.add_record(json.dumps(progress(0, None, None)).encode(), "props/r1/progress")
    assert undefined.overview()["runs"][0]["best"] == {"bound_cost": None, "bound_collision": None}


def test_run_pages_have_stable_urls_and_the_api_answers_for_a_run_from_disk(tmp_path):
    """The server in this process (no browser): /, /runs/<run> (also for a run not seen yet) and
    /compare serve the page; an id that cannot be a run's is 404; the run from disk is in the API."""
    require_extra()
    from coordinator.dashboard.server import serve

    run = tmp_path / "runs" / "r1"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"config": {"run_id": "r1", "max_iterations": 5}}))
    (run / "progress.jsonl").write_text("".join(json.dumps(progress(i, 30.0)) + "\n" for i in range(3)))
    ready, stop = [], threading.Event()
    thread = threading.Thread(target=serve, args=("127.0.0.1:0", [f"tcp/127.0.0.1:{free_port()}"], None, tmp_path / "runs"),
                              kwargs={"on_ready": ready.append, "stop": stop}, daemon=True)
    thread.start()
    try:
        url = wait_for("the server", lambda: ready and ready[0], 20)

        def get(path: str) -> tuple[int, str, str]:
            try:
                with urllib.request.urlopen(url + path, timeout=5) as r:
                    return r.status, r.headers["content-type"], r.read().decode()
            except urllib.error.HTTPError as e:
                return e.code, e.headers["content-type"], e.read().decode()

        page = get("")
        assert page[0] == 200 and page[1].startswith("text/html") and "/static/dashboard.js" in page[2]
        for path in ("runs/r1", "runs/r1/", "runs/not-seen-yet", "compare?runs=r1,r2", "runs"):
            assert get(path) == page, path
        for path in ("runs/bad%20id", "runs/a.b", "runs/" + "x" * 65):
            code, kind, body = get(path)
            assert code == 404 and "run id" in json.loads(body)["error"], path
        assert get("api/runs/nope")[0] == 404
        detail = json.loads(get("api/runs/r1")[2])
        assert [r["it"] for r in detail["rows"]] == [0, 1, 2] and detail["summary"]["state"] == "stopped"
        assert detail["bus"]["state"] in ("waiting", "off")  # nobody listens on that port
        assert detail["summary"]["eta"] is None
    finally:
        stop.set()
        thread.join(15)
    assert not thread.is_alive()


def test_listen_accepts_host_port_and_http_urls():
    require_extra()
    from coordinator.dashboard.server import parse_listen

    assert parse_listen("127.0.0.1:8050") == ("127.0.0.1", 8050)
    assert parse_listen("http://0.0.0.0:9000/") == ("0.0.0.0", 9000)
    assert parse_listen("[::1]:8050") == ("::1", 8050)
    with pytest.raises(ValueError, match="no port"):
        parse_listen("localhost")
    with pytest.raises(ValueError, match="plain http"):
        parse_listen("https://127.0.0.1:8050")


def test_without_the_extra_the_command_says_how_to_install_it(monkeypatch):
    from typer.testing import CliRunner

    import coordinator.dashboard
    from coordinator.cli import app

    for name in [m for m in sys.modules if m.startswith(("coordinator.dashboard.server", "starlette", "uvicorn"))]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.delattr(coordinator.dashboard, "server", raising=False)
    monkeypatch.setitem(sys.modules, "starlette", None)  # import starlette -> ImportError(name="starlette")
    # (A config file that is not there: were the server imported after all, the command would end at once.)
    result = CliRunner().invoke(app, ["dashboard", "--listen", "127.0.0.1:0", "--zenoh-config", "/nonexistent.json5"])
    assert result.exit_code == 2
    assert "pip install 'props-zenoh[dashboard]'" in result.output


# ---- headless Chromium over the DevTools protocol ----------------------------------------------------

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--disable-extensions", "--hide-scrollbars", "--mute-audio"]


def chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


class Browser:
    """Headless Chromium with --remote-debugging-pipe: commands on its fd 3, answers on its fd 4,
    NUL-separated JSON. `open(url)` gives a page session to `evaluate` in and `screenshot`."""

    def __init__(self, profile_dir: Path, width: int = 1400, height: int = 1000) -> None:
        self.width, self.height = width, height
        to_r, to_w = os.pipe()
        from_r, from_w = os.pipe()
        hi_r, hi_w = fcntl.fcntl(to_r, fcntl.F_DUPFD, 100), fcntl.fcntl(from_w, fcntl.F_DUPFD, 100)  # clear of 3 and 4
        os.close(to_r)
        os.close(from_w)
        self.log = open(f"{profile_dir}-chromium.log", "wb")  # noqa: SIM115 (closed in close())
        # bash (dash takes no fd above 9) moves our pipe ends to fds 3 and 4 and execs chromium: no preexec_fn.
        self.proc = subprocess.Popen(
            ["bash", "-c", f'exec "$0" "$@" 3<&{hi_r} 4>&{hi_w} {hi_r}<&- {hi_w}>&-', chromium(), *CHROMIUM_FLAGS,
             f"--user-data-dir={profile_dir}", "--remote-debugging-pipe", f"--window-size={width},{height}", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=self.log, stderr=self.log, pass_fds=(hi_r, hi_w),
        )
        os.close(hi_r)
        os.close(hi_w)
        self.w = os.fdopen(to_w, "wb", buffering=0)
        self.r = os.fdopen(from_r, "rb", buffering=0)
        self.next_id, self.replies, self.closed = 0, {}, False
        self.cond = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        buf = b""
        while chunk := self.r.read(1 << 16):
            *msgs, buf = (buf + chunk).split(b"\0")
            for m in msgs:
                obj = json.loads(m)
                if "id" in obj:
                    with self.cond:
                        self.replies[obj["id"]] = obj
                        self.cond.notify_all()
        with self.cond:
            self.closed = True
            self.cond.notify_all()

    def send(self, method: str, params: dict | None = None, session: str | None = None, timeout: float = 30) -> dict:
        with self.cond:
            self.next_id += 1
            mid = self.next_id
        self.w.write(json.dumps({"id": mid, "method": method, "params": params or {}, **({"sessionId": session} if session else {})}).encode() + b"\0")
        with self.cond:
            if not self.cond.wait_for(lambda: mid in self.replies or self.closed, timeout):
                raise TimeoutError(f"chromium did not answer {method} within {timeout}s")
            if mid not in self.replies:
                raise RuntimeError(f"chromium exited before answering {method} (exit status {self.proc.poll()})")
            reply = self.replies.pop(mid)
        if "error" in reply:
            raise RuntimeError(f"{method}: {reply['error']}")
        return reply.get("result", {})

    def _metrics(self, session: str, height: int) -> None:
        self.send("Emulation.setDeviceMetricsOverride", {"width": self.width, "height": height, "deviceScaleFactor": 1, "mobile": False}, session)

    def open(self, url: str) -> str:
        session = self.send("Target.attachToTarget", {"targetId": self.send("Target.createTarget", {"url": url})["targetId"], "flatten": True})["sessionId"]
        self._metrics(session, self.height)
        return session

    def evaluate(self, session: str, expression: str):
        r = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True}, session)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expression[:60]}...: {r['exceptionDetails'].get('exception', {}).get('description', r['exceptionDetails'])}")
        return r["result"].get("value")

    def screenshot(self, session: str, path: Path, min_height: int | None = None) -> Path:
        """The whole page, however long (and at least min_height, the window's height unless given)."""
        self._metrics(session, min_height or self.height)
        height = max(min_height or self.height, int(self.evaluate(session, "document.documentElement.scrollHeight")))
        self._metrics(session, height)
        time.sleep(0.3)  # the page's charts take the new size (a resize event)
        clip = {"x": 0, "y": 0, "width": self.width, "height": height, "scale": 1}
        Path(path).write_bytes(base64.b64decode(self.send("Page.captureScreenshot", {"format": "png", "clip": clip}, session)["data"]))
        self._metrics(session, self.height)
        return Path(path)

    def close(self) -> None:
        try:
            if self.proc.poll() is None and not self.closed:
                self.send("Browser.close", timeout=10)
        except (RuntimeError, TimeoutError, OSError):
            pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        for f in (self.w, self.r, self.log):
            f.close()


# ---- real runs, the real command ----------------------------------------------------------------------


class Procs:
    """Subprocesses of one test, each in its own process group, all ended at teardown."""

    def __init__(self, tmp: Path) -> None:
        self.tmp, self.procs = tmp, []

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        with open(self.tmp / f"{name}.out", "w") as out, open(self.tmp / f"{name}.err", "w") as err:
            p = subprocess.Popen(argv, cwd=self.tmp, env=ENV, stdout=out, stderr=err, text=True, start_new_session=True)
        p.name = name
        self.procs.append(p)
        return p

    def text(self, name: str, which: str = "err") -> str:
        path = self.tmp / f"{name}.{which}"
        return path.read_text()[-3000:] if path.exists() else ""

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)


@pytest.fixture
def procs(tmp_path):
    ps = Procs(tmp_path)
    yield ps
    ps.close()


def coordinator_argv(run_id: str, run_dir: Path, *where: str, iterations: int, workers: int, config: Path | None = None,
                     seed: int = 3) -> list[str]:
    return [sys.executable, "-m", "coordinator.cli", "start", "--task", "quadratic", "-M", "20", "-L", "2",
            "--max-iterations", str(iterations), "--seed", str(seed), "--run-id", run_id, "--run-dir", str(run_dir),
            "--certify-samples", "100", *(["--config", str(config)] if config else []), *where,
            "--local-workers", str(workers), "--no-display"]


def worker_argv(run_id: str, *where: str) -> list[str]:
    return [sys.executable, "-m", "rollout_worker.cli", *where, "--run", run_id, "--procs", "1", "--exit-when-done"]


def start_dashboard(procs: Procs, *args: str, timeout: float = 30) -> str:
    """`props-coord dashboard` on a free port; its URL, once it says it."""
    p = procs.start("dashboard", [sys.executable, "-m", "coordinator.cli", "dashboard", "--listen", "127.0.0.1:0", *args])
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = re.search(r"dashboard on (http://\S+)", procs.text("dashboard", "out"))
        if m:
            return m.group(1)
        assert p.poll() is None, f"the dashboard exited ({p.returncode}): {procs.text('dashboard')}"
        time.sleep(0.05)
    raise AssertionError(f"the dashboard did not start within {timeout}s: {procs.text('dashboard')}")


def get_json(url: str):
    with urllib.request.urlopen(url, timeout=5) as r:
        return json.loads(r.read())


def wait_for(what: str, predicate, timeout: float, every: float = 0.1):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout}s waiting for {what}")


def run_state(url: str, run_id: str) -> str | None:
    for s in get_json(url + "api/runs")["runs"]:
        if s["run"] == run_id:
            return s["state"]
    return None


def jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


INTEGER = re.compile(r"-?\d+")


def page_state(browser: Browser, page: str, run_id: str | None = None) -> dict:
    """What a page drew: per chart its points, legend (the labels uPlot shows) and iteration ticks;
    `plotted` (the arrays given to the charts); with run_id, that run's rows, summary and tiles."""
    return browser.evaluate(page, f"""(() => {{
        const D = PROPS_DASHBOARD, r = D.runs[{json.dumps(run_id)}];
        const charts = Object.fromEntries([...document.querySelectorAll('.chart')].map(c => [c.dataset.chart, {{
            points: +c.dataset.points, legend: JSON.parse(c.dataset.legend), xticks: JSON.parse(c.dataset.xticks || "[]"),
            shown: [...c.querySelectorAll('.u-legend .u-series')].map(e => e.textContent.trim()).filter(t => t !== "iteration"),
            why: c.querySelector('.why').textContent}}]));
        const tiles = Object.fromEntries([...document.querySelectorAll('.tile')].map(t => [t.dataset.field,
            [t.querySelector('.v').textContent, t.querySelector('.v').dataset.value]]));
        return {{view: D.view, polls: D.polls, errors: D.errors, charts, plotted: D.plotted, tiles,
                 rows: r ? r.rows : null, summary: r ? r.summary : null}};
    }})()""")


def open_page(browser: Browser, url: str, view: str) -> str:
    """A new tab on `url`, once its script has polled the server."""
    page = browser.open(url)
    wait_for(f"the {view} page at {url}", lambda: browser.evaluate(
        page, f"!!window.PROPS_DASHBOARD && PROPS_DASHBOARD.view === {json.dumps(view)} && PROPS_DASHBOARD.polls > 0"), 20)
    return page


def assert_integer_ticks(charts: dict) -> None:
    for name, chart in charts.items():
        if chart["points"]:
            assert chart["xticks"] and all(INTEGER.fullmatch(t) for t in chart["xticks"]), (name, chart["xticks"])


def expected_cost_legend(records: list[dict], thresholds: dict) -> list[str]:
    """The cost chart's series that have something to draw, in order: nothing for a bound never
    defined, a vacuous marker only where a bound reached b, a threshold only where there is one."""
    b = records[-1]["b"]
    bounds = [r["bound"]["cost"] for r in records if r["bound"]["cost"] is not None]
    predicted = [r["predicted_bound"] for r in records if r["predicted_bound"] is not None]
    return [key for key, drawn in (("empirical", True), ("bound", bool(bounds)), ("predicted", bool(predicted)),
                                   ("bound_vacuous", any(v >= b for v in bounds)), ("predicted_vacuous", any(v >= b for v in predicted)),
                                   ("threshold", thresholds.get("bound_threshold") is not None)) if drawn]


def assert_page_equals_progress(browser: Browser, page: str, run_id: str, records: list[dict]) -> None:
    """What the run's page received, plotted and shows is what its progress.jsonl says."""
    got = page_state(browser, page, run_id)
    b = records[-1]["b"]
    n = len(records)
    assert [r["it"] for r in got["rows"]] == [r["iteration"] for r in records] == list(range(n))
    for row, rec in zip(got["rows"], records):  # exact: JSON floats round-trip through the page
        assert row["cost_mean"] == rec["cost"]["mean"] and row["collision_rate"] == rec["collision_rate"]
        assert (row["bound_cost"], row["bound_collision"]) == (rec["bound"]["cost"], rec["bound"]["collision"])
        assert row["predicted"] == rec["predicted_bound"] and row["mu"] == rec["policy"]["mu"]
        assert row["sigma"] == [abs(v) for v in rec["policy"]["factor"]]  # diagonal policy
        assert (row["workers"], row["rollouts_per_s"]) == (rec["workers"], rec["rollouts_per_s"])
    charts = got["charts"]
    assert {name: c["points"] for name, c in charts.items()} == dict.fromkeys(["cost", "collision", "throughput", "mu", "sigma"], n)
    assert_integer_ticks(charts)
    cost, collision = got["plotted"]["cost"], got["plotted"]["collision"]
    assert cost["x"] == list(range(n)) and cost["series"]["empirical"] == [r["cost"]["mean"] for r in records]
    # Bounds are drawn clipped at the trivial value, with a marker where vacuous; none is undefined here.
    assert cost["series"]["bound"] == [min(r["bound"]["cost"], b) for r in records]
    assert cost["series"]["bound_vacuous"] == [b if r["bound"]["cost"] >= b else None for r in records]
    assert collision["series"]["bound"] == [min(r["bound"]["collision"], 1.0) for r in records]
    names = records[0]["policy"]["gain_names"]
    assert [got["plotted"]["mu"]["series"][g] for g in names] == [[r["policy"]["mu"][i] for r in records] for i in range(len(names))]
    # The legend has an entry for each series drawn, and for nothing else.
    assert cost["drawn"] == expected_cost_legend(records, got["summary"]["thresholds"])
    for name, chart in charts.items():
        assert chart["shown"] == chart["legend"] == got["plotted"][name]["legend"], name
    last, tiles = records[-1], got["tiles"]
    assert json.loads(tiles["iterations"][1]) == n
    assert json.loads(tiles["cost_mean"][1]) == last["cost"]["mean"]
    assert tiles["cost_mean"][0] == f"{last['cost']['mean']:.4g}"
    assert json.loads(tiles["bound_cost"][1]) == last["bound"]["cost"]
    assert tiles["bound_cost"][0] == (f"{last['bound']['cost']:.4g}" if last["bound"]["cost"] < b else f"vacuous (>= {b:g})")
    assert json.loads(tiles["bound_collision"][1]) == last["bound"]["collision"]
    assert json.loads(tiles["collision_rate"][1]) == last["collision_rate"]
    assert tiles["collision_rate"][0] == f"{100 * last['collision_rate']:.1f}%"
    assert json.loads(tiles["rollouts_per_s"][1]) == last["rollouts_per_s"]


class Scene:
    """The runs the browser tests look at, on one dashboard (`--connect` the live run's router,
    `--runs` the directory of the other two): `done` finished before anything looked at it, `killed`
    was SIGKILLed (coordinator and its local worker) after a few iterations, `live` starts after the
    dashboard and runs once `start_worker()` gives it a worker; its directory is not under --runs, so
    what the page has of it came over the bus."""

    def __init__(self, tmp: Path) -> None:
        self.tmp, self.procs, self.browser, self.worker = tmp, Procs(tmp), None, None
        try:
            self._start()
        except BaseException:
            self.close()
            raise

    def _start(self) -> None:
        tmp = self.tmp
        tag = uuid.uuid4().hex[:6]
        self.done_id, self.killed_id, self.live_id = f"dash-done-{tag}", f"dash-killed-{tag}", f"dash-live-{tag}"
        self.runs = tmp / "runs"
        self.dirs = {self.done_id: self.runs / self.done_id, self.killed_id: self.runs / self.killed_id,
                     self.live_id: tmp / "live" / self.live_id}
        # Slow rollouts (a busy loop in the quadratic task): the page sees a run grow, and a kill lands mid-run.
        slow = tmp / "slow.toml"
        slow.write_text("[task_params]\nwork = 30000\n")
        self.done = self.procs.start("done", coordinator_argv(self.done_id, self.dirs[self.done_id], "--listen", f"tcp/127.0.0.1:{free_port()}",
                                                              iterations=6, workers=1))
        killed = self.procs.start("killed", coordinator_argv(self.killed_id, self.dirs[self.killed_id], "--listen", f"tcp/127.0.0.1:{free_port()}",
                                                             iterations=60, workers=1, config=slow, seed=5))
        self.live_ep = f"tcp/127.0.0.1:{free_port()}"
        self.url = start_dashboard(self.procs, "--connect", self.live_ep, "--runs", str(self.runs))
        self.live = self.procs.start("live", coordinator_argv(self.live_id, self.dirs[self.live_id], "--listen", self.live_ep, iterations=16,
                                                              workers=0, config=slow, seed=11))
        self.browser = Browser(tmp / "chromium-profile", width=1400, height=1000)
        progress_file = self.dirs[self.killed_id] / "progress.jsonl"
        wait_for("3 iterations of the run to kill", lambda: progress_file.exists() and len(jsonl(progress_file)) >= 3, 90)
        os.killpg(killed.pid, signal.SIGKILL)  # the coordinator and its local worker: no goodbye on the bus or on disk
        killed.wait(10)

    def start_worker(self) -> None:
        """The live run's worker, once the dashboard has the run (its subscribers are in place): every record goes by it."""
        if self.worker is None:
            wait_for("the live run on the dashboard", lambda: run_state(self.url, self.live_id) == "running", 40)
            self.worker = self.procs.start("worker", worker_argv(self.live_id, "--connect", self.live_ep))

    def wait_finished(self) -> None:
        self.start_worker()
        assert self.done.wait(60) == 0, self.procs.text("done")
        assert self.live.wait(120) == 0, self.procs.text("live")
        for run_id in (self.done_id, self.live_id):
            wait_for(f"{run_id} finished on the dashboard", lambda r=run_id: run_state(self.url, r) == "finished", 20)
        wait_for("the live run's certificate", lambda: get_json(f"{self.url}api/runs/{self.live_id}")["summary"]["certificate"], 10)

    def records(self, run_id: str) -> list[dict]:
        return jsonl(self.dirs[run_id] / "progress.jsonl")

    def screenshot(self, page: str, name: str, docs: bool = True, min_height: int | None = None) -> Path:
        """Into the test's directory; with PROPS_UPDATE_SCREENSHOT=1 also into docs/ (the README's pictures)."""
        shot = self.browser.screenshot(page, self.tmp / name, min_height)
        if docs and os.environ.get("PROPS_UPDATE_SCREENSHOT") == "1":
            shutil.copyfile(shot, ROOT / "docs" / name)
        return shot

    def close(self) -> None:
        if self.browser is not None:
            self.browser.close()
        self.procs.close()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    require_extra()
    require_chromium()
    sc = Scene(tmp_path_factory.mktemp("dashboard"))
    yield sc
    sc.close()


@pytest.mark.slow
@pytest.mark.timeout(300)  # with the Scene's start: three runs, one killed part way
def test_the_index_lists_a_finished_run_from_disk_a_killed_one_and_a_live_one_and_selects_runs_to_overlay(scene):
    browser, url = scene.browser, scene.url
    page = open_page(browser, url, "index")
    wanted = {scene.done_id: "finished", scene.killed_id: "stopped", scene.live_id: "running"}

    def index() -> dict:
        return browser.evaluate(page, """Object.fromEntries([...document.querySelectorAll('#runs-index tbody tr')].map(tr => [tr.dataset.run, {
            state: tr.dataset.state, hidden: tr.hidden, href: tr.querySelector('td[data-col="run"] a').getAttribute('href'),
            cells: Object.fromEntries([...tr.querySelectorAll('td')].map(td => [td.dataset.col, [td.textContent, td.dataset.value ?? null]]))}]))""")

    def all_there() -> dict | None:
        got = index()
        if all((got.get(r) or {}).get("state") == s for r, s in wanted.items()) and got[scene.done_id]["cells"]["certified"][0] == "yes":
            return got
        return None

    rows = wait_for("the three runs on the index", all_there, 60)
    done_records = scene.records(scene.done_id)
    for run_id, row in rows.items():
        if run_id not in wanted:
            continue
        cells = row["cells"]
        assert row["href"] == f"/runs/{run_id}" and not row["hidden"]
        assert (cells["task"][0], cells["algorithm"][0]) == ("quadratic", "props")
        assert cells["source"][0] == ("bus" if run_id == scene.live_id else "dir")
        assert cells["certified"][0] == ("yes" if run_id == scene.done_id else "no")
    done = rows[scene.done_id]["cells"]
    heads = browser.evaluate(page, "Object.fromEntries([...document.querySelectorAll('#runs-index th')].map(th => [th.dataset.col, th.textContent]))")
    assert (heads["certified"], heads["best_cost"], heads["best_collision"]) == (
        "held-out certificate", "best in-run bound: cost", "best in-run bound: P(collision)")
    best = min((r["bound"]["cost"], r["iteration"]) for r in done_records if r["bound"]["cost"] is not None)
    assert json.loads(done["best_cost"][1]) == best[0] and done["best_cost"][0].endswith(f"(it {best[1]})")
    assert done["iterations"][0] == "6 / 6" and rows[scene.done_id]["state"] == "finished"
    assert rows[scene.killed_id]["cells"]["state"][0] == "gone (not finished)"
    # Filter by text, then by state; the filter is kept in the page's address.
    browser.evaluate(page, f"""(() => {{ const f = document.getElementById('filter'); f.value = {json.dumps(scene.killed_id)};
                                        f.dispatchEvent(new Event('input')); }})()""")
    assert [r for r, row in index().items() if not row["hidden"]] == [scene.killed_id]
    assert browser.evaluate(page, "location.search") == f"?q={scene.killed_id}"
    browser.evaluate(page, """(() => { const f = document.getElementById('filter'); f.value = ''; f.dispatchEvent(new Event('input'));
                                       const s = document.getElementById('state-filter'); s.value = 'finished'; s.dispatchEvent(new Event('change')); })()""")
    shown = [r for r, row in index().items() if not row["hidden"]]
    assert scene.done_id in shown and scene.killed_id not in shown and scene.live_id not in shown
    browser.evaluate(page, """(() => { const s = document.getElementById('state-filter'); s.value = 'all'; s.dispatchEvent(new Event('change')); })()""")
    # Two runs selected: the overlay link names both.
    assert browser.evaluate(page, "document.getElementById('compare-selected').getAttribute('aria-disabled')") == "true"
    for run_id in (scene.done_id, scene.live_id):
        browser.evaluate(page, f"document.querySelector('tr[data-run={json.dumps(run_id)}] input.select').click()")
    href = browser.evaluate(page, "document.getElementById('compare-selected').getAttribute('href')")
    assert href.startswith("/compare?runs=") and set(href.split("=", 1)[1].split(",")) == {scene.done_id, scene.live_id}
    # The killed run's directory, read to its end: every iteration it wrote before the kill.
    killed = len(scene.records(scene.killed_id))
    wait_for("the killed run read to its end", lambda: index()[scene.killed_id]["cells"]["iterations"][0] == f"{killed} / 60", 10)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_the_run_page_at_its_url_plots_a_live_run_as_it_grows_with_integer_iteration_ticks(scene):
    browser = scene.browser
    page = open_page(browser, f"{scene.url}runs/{scene.live_id}", "run")
    scene.start_worker()

    def points() -> int:
        return page_state(browser, page)["charts"]["cost"]["points"]

    # Two or three iterations: where a free axis would put a tick at 0.5 or 2.5.
    first = wait_for("the first plotted iterations", lambda: points() >= 2 and points(), 60)
    early = page_state(browser, page, scene.live_id)
    assert_integer_ticks(early["charts"])
    assert early["view"] == "run" and early["summary"]["run"] == scene.live_id and early["summary"]["state"] == "running"
    assert early["tiles"]["eta"][0] != "-" and "none" not in early["tiles"]["workers"][0]
    later = wait_for("more plotted iterations", lambda: points() >= first + 3 and points(), 60)
    seen = browser.evaluate(page, f"PROPS_DASHBOARD.runs[{json.dumps(scene.live_id)}].rows.length")
    assert seen >= later > first  # the same page, never reloaded: it grew as iterations came
    wait_for("a longer series for the picture", lambda: points() >= 10, 60)
    grown = page_state(browser, page, scene.live_id)
    assert_integer_ticks(grown["charts"])
    for chart in grown["charts"].values():
        assert chart["shown"] == chart["legend"]
    scene.screenshot(page, "dashboard.png")
    index = open_page(browser, scene.url, "index")  # the index with a run in progress, for the picture
    time.sleep(1.5)
    scene.screenshot(index, "dashboard-index.png", min_height=260)
    # Log scale and smoothing: the batch means are averaged over the last 3, bounds drawn as published.
    browser.evaluate(page, """(() => { document.getElementById('opt-log').click(); const s = document.getElementById('opt-smooth');
                                       s.value = '3'; s.dispatchEvent(new Event('change')); })()""")
    assert browser.evaluate(page, "location.search") == "?log=1&smooth=3"
    wait_for("the charts redrawn", lambda: browser.evaluate(page, "PROPS_DASHBOARD.plotted.cost.legend[0]").endswith("mean of last 3)"), 10)
    smoothed = page_state(browser, page, scene.live_id)
    rows = {r["it"]: r for r in smoothed["rows"]}
    cost = smoothed["plotted"]["cost"]
    for i, it in enumerate(cost["x"]):
        window = [rows[j]["cost_mean"] for j in range(max(0, it - 2), it + 1)]
        assert cost["series"]["empirical"][i] == pytest.approx(sum(window) / len(window)) or rows[it]["cost_mean"] <= 0
        bound = rows[it]["bound_cost"]
        assert cost["series"]["bound"][i] == (min(bound, smoothed["summary"]["b"]) if bound and bound > 0 else None)
    assert_integer_ticks(smoothed["charts"])


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_the_overlay_draws_two_runs_on_the_same_axes(scene):
    browser = scene.browser
    scene.wait_finished()
    ids = [scene.done_id, scene.live_id]
    page = open_page(browser, f"{scene.url}compare?runs={','.join(ids)}", "compare")
    wait_for("both runs overlaid", lambda: browser.evaluate(page, "(PROPS_DASHBOARD.plotted.cost || {legend: []}).legend.length") == 2, 20)
    time.sleep(1.5)  # one more poll: every record is in
    got = page_state(browser, page)
    records = {run_id: scene.records(run_id) for run_id in ids}
    longest = max(len(r) for r in records.values())
    for name in ("cost", "bound_cost", "collision", "bound_collision", "throughput"):
        chart = got["charts"][name]
        assert chart["legend"] == chart["shown"] == ids and chart["points"] == longest, name
        assert got["plotted"][name]["x"] == list(range(longest))
    assert_integer_ticks(got["charts"])
    for run_id, recs in records.items():
        pad = [None] * (longest - len(recs))
        assert got["plotted"]["cost"]["series"][run_id] == [r["cost"]["mean"] for r in recs] + pad
        assert got["plotted"]["collision"]["series"][run_id] == [r["collision_rate"] for r in recs] + pad
        b = recs[-1]["b"]
        # A vacuous bound is a hollow marker at b, not a value of the line.
        assert got["plotted"]["bound_cost"]["series"][run_id] == [r["bound"]["cost"] if r["bound"]["cost"] < b else None for r in recs] + pad
        assert got["plotted"]["bound_cost"]["marks"][run_id] == [[r["iteration"], b] for r in recs if r["bound"]["cost"] >= b]
    legend = browser.evaluate(page, "[...document.querySelectorAll('.runs-legend tr')].map(tr => [tr.dataset.run, tr.querySelector('a').getAttribute('href')])")
    assert legend == [[run_id, f"/runs/{run_id}"] for run_id in ids]
    scene.screenshot(page, "dashboard-compare.png", min_height=300)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_killed_run_shows_its_coordinator_gone_with_no_eta_and_no_live_worker(scene):
    browser = scene.browser
    records = scene.records(scene.killed_id)
    page = open_page(browser, f"{scene.url}runs/{scene.killed_id}", "run")
    wait_for("the killed run's page", lambda: page_state(browser, page, scene.killed_id)["charts"]["cost"]["points"] == len(records), 20)
    got = page_state(browser, page, scene.killed_id)
    summary = got["summary"]
    assert summary["state"] == "stopped" and summary["eta"] is None and summary["workers_now"] is None
    # "gone" while the dashboard reaches the bus, "not seen" once the live run's router (the bus) ended with it.
    assert re.match(rf"coordinator (gone|not seen) after iteration {len(records) - 1}: not (on the bus and not )?finished", summary["state_text"])
    assert got["tiles"]["eta"] == ["none: the coordinator is gone (no ETA without it)", "gone"]
    assert got["tiles"]["workers"][0] == f"none live ({records[-1]['workers']} at iteration {len(records) - 1})"
    assert got["tiles"]["batch"][0] == "none (coordinator gone)"
    assert browser.evaluate(page, "document.querySelector('.runhead .badge').textContent") == "gone (not finished)"
    assert browser.evaluate(page, "document.querySelector('.gone-note').textContent") == summary["state_text"]
    assert not browser.evaluate(page, "[...document.querySelectorAll('.side h3')].some(h => h.textContent.startsWith('Workers'))")
    assert_integer_ticks(got["charts"])
    scene.screenshot(page, "dashboard-killed.png", docs=False)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_every_number_of_the_finished_and_the_live_run_is_their_progress_jsonl(scene):
    browser, url = scene.browser, scene.url
    scene.wait_finished()
    for run_id in (scene.done_id, scene.live_id):
        page = open_page(browser, f"{url}runs/{run_id}", "run")
        records = scene.records(run_id)
        wait_for(f"{run_id} drawn", lambda r=run_id, p=page: page_state(browser, p, r)["charts"]["cost"]["points"] == len(records)
                 and page_state(browser, p, r)["summary"]["certificate"], 20)
        time.sleep(1.5)  # one more poll: the last record and state are drawn
        assert get_json(f"{url}api/runs/{run_id}/progress") == records
        assert_page_equals_progress(browser, page, run_id, records)
        summary = page_state(browser, page, run_id)["summary"]
        assert summary["source"] == ("dir" if run_id == scene.done_id else "bus")
        assert summary["stopped_by"] == {"bound_threshold": False, "max_iterations": True} and summary["eta"] is None
        cert = json.loads((scene.dirs[run_id] / "certificate.json").read_text())
        assert [t["cost_bound"] for t in summary["certificate"]["targets"]] == [t["cost_bound"] for t in cert["targets"]]
        assert browser.evaluate(page, "[...document.querySelectorAll('.cert')].map(e => e.textContent)") == [t["text"] for t in cert["targets"]]
        assert_the_claim_is_the_certificate_and_the_in_run_bound_is_named(browser, page, cert)
        # A link from the run's page back to the index, and one to overlay it with another run.
        assert browser.evaluate(page, "document.querySelector('#crumbs a').getAttribute('href')") == "/"
        other = scene.live_id if run_id == scene.done_id else scene.done_id
        browser.evaluate(page, f"""(() => {{ const s = document.getElementById('compare-with'); s.value = {json.dumps(other)};
                                            s.dispatchEvent(new Event('change')); }})()""")
        assert browser.evaluate(page, "document.getElementById('compare-go').getAttribute('href')") == f"/compare?runs={run_id},{other}"
    assert get_json(url + "api/runs")["unreadable"] == 0


def assert_the_claim_is_the_certificate_and_the_in_run_bound_is_named(browser: Browser, page: str, cert: dict) -> None:
    """A finished run's page: the held-out certificate first, as the claim, with its joint level; the
    paper's bound called the in-run bound everywhere, with what it is not (a guarantee, robust to lies)."""
    shown = browser.evaluate(page, """(() => ({
        text: document.body.innerText,
        tiles: [...document.querySelectorAll('.tile')].map(t => [t.dataset.field, t.querySelector('.k').textContent]),
        side: [...document.querySelectorAll('.side h3')].map(h => h.textContent),
        joint: [...document.querySelectorAll('.cert-joint')].map(e => e.textContent),
        note: document.querySelector('.run .note').textContent.replace(/\\s+/g, ' '),
        legends: Object.fromEntries([...document.querySelectorAll('.chart')].map(c => [c.dataset.chart, JSON.parse(c.dataset.legend)])),
    }))()""")
    assert "PAC" not in shown["text"]
    assert shown["tiles"][0] == ["certificate", "the claim: held-out certificate"]
    tiles = dict(shown["tiles"])
    assert tiles["bound_cost"].startswith("in-run bound on cost") and tiles["bound_collision"].startswith("in-run bound on P(collision)")
    assert shown["side"][0] == (f"The claim: held-out certificate (claim {cert['claim']}), on samples drawn after the policy "
                                "was fixed, each on its own audit coin")
    assert shown["joint"] == [cert["joint"]]
    assert "it is not a guarantee, and not robust to lying workers" in shown["note"] and "The claim is the held-out certificate" in shown["note"]
    delta = cert["delta"]
    assert f"in-run bound (eq. 5, delta/2 = {float(f'{delta / 2:.4g}'):g})" in shown["legends"]["cost"]
    assert "in-run bound on P(collision) (eq. 5, delta/2)" in shown["legends"]["collision"]


# ---- the secure profile --------------------------------------------------------------------------------

CERT_DIR_IN_FILES = "/etc/props/certs"


def secure_profile(name: str, certs: Path, tmp: Path) -> Path:
    text = (ROOT / "deploy" / "zenoh" / name).read_text()
    assert CERT_DIR_IN_FILES in text
    path = tmp / name
    path.write_text(text.replace(CERT_DIR_IN_FILES, str(certs)))
    return path


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed: cannot make the certificates")
def test_dashboard_follows_a_run_through_the_secure_router_as_an_observer(procs, tmp_path):
    """The coordinator is the router of router-secure.json5; the dashboard connects with
    observer-secure.json5, whose access control lets it subscribe and ask for status only."""
    require_extra()
    certs = tmp_path / "certs"
    subprocess.run(["bash", str(ROOT / "deploy" / "certs" / "make-certs.sh"), "--observer", "--worker", "worker", str(certs)],
                   check=True, capture_output=True, timeout=60)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    run_id = "dash-sec-" + uuid.uuid4().hex[:6]
    url = start_dashboard(procs, "--connect", endpoint, "--zenoh-config", str(secure_profile("observer-secure.json5", certs, tmp_path)))
    coord = procs.start("coordinator", coordinator_argv(run_id, tmp_path / "run", "--listen", endpoint, "--zenoh-config",
                                                        str(secure_profile("router-secure.json5", certs, tmp_path)), iterations=4, workers=0))
    wait_for("the run on the dashboard through TLS", lambda: run_state(url, run_id) == "running", 40)
    assert get_json(url + "api/runs")["bus"]["state"] == "connected"
    procs.start("worker", worker_argv(run_id, "--connect", endpoint, "--zenoh-config", str(secure_profile("worker-secure.json5", certs, tmp_path))))
    assert coord.wait(80) == 0, procs.text("coordinator")
    wait_for("the run finished on the dashboard", lambda: run_state(url, run_id) == "finished", 20)
    # Its router was the coordinator's own: the page says it went away (no token DELETE can come).
    wait_for("the router gone on the dashboard", lambda: get_json(url + "api/runs")["bus"]["state"] == "lost", 10)
    overview = get_json(url + "api/runs")
    assert overview["unreadable"] == 0
    assert get_json(f"{url}api/runs/{run_id}/progress") == jsonl(tmp_path / "run" / "progress.jsonl")
    summary = get_json(f"{url}api/runs/{run_id}")["summary"]
    assert summary["certificate"] is not None and summary["events"]["run_finished"] == 1
    assert all(math.isfinite(t["cost_bound"]) for t in summary["certificate"]["targets"])


# ---- the stop button ------------------------------------------------------------------------------------


def start_named_dashboard(procs: Procs, name: str, *args: str, timeout: float = 30) -> str:
    """start_dashboard under another name: several dashboards in one test."""
    p = procs.start(name, [sys.executable, "-m", "coordinator.cli", "dashboard", "--listen", "127.0.0.1:0", *args])
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = re.search(r"dashboard on (http://\S+)", procs.text(name, "out"))
        if m:
            return m.group(1)
        assert p.poll() is None, f"the dashboard exited ({p.returncode}): {procs.text(name)}"
        time.sleep(0.05)
    raise AssertionError(f"the dashboard did not start within {timeout}s: {procs.text(name)}")


def stop_ui(browser: Browser, page: str) -> dict:
    return browser.evaluate(page, """(() => { const b = document.getElementById('stop-run'), n = document.getElementById('stop-note');
        return {shown: !!b && !b.hidden, disabled: !!b && b.disabled, label: b ? b.textContent : null,
                note: n && !n.hidden ? n.textContent : null, note_state: n ? n.dataset.state : null,
                state: document.querySelector('section.run').dataset.state, asked: window.__asked || null}; })()""")


def press_stop(browser: Browser, page: str, confirm: bool) -> None:
    """Press the stop button, answering its confirmation with `confirm` (the question is kept in window.__asked)."""
    browser.evaluate(page, f"""(() => {{ window.confirm = q => {{ window.__asked = q; return {json.dumps(confirm)}; }};
                                        document.getElementById('stop-run').click(); }})()""")


def slow_quadratic(tmp: Path, work: int = 6000) -> Path:
    """Rollouts slow enough that a run is still going when the page is looked at (~50 rollouts/s)."""
    slow = tmp / "slow.toml"
    slow.write_text(f"[task_params]\nwork = {work}\n")
    return slow


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_the_stop_button_ends_a_live_run_at_an_iteration_boundary(procs, tmp_path):
    """A live run's page has a stop button; cancelling its confirmation does nothing, accepting it
    ends the run at its next iteration boundary (final_policy.json: stopped_by.stop_requested), and
    the button goes once the run has finished."""
    require_extra()
    require_chromium()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_id = "dash-stop-" + uuid.uuid4().hex[:6]
    url = start_dashboard(procs, "--connect", endpoint)
    coord = procs.start("coordinator", coordinator_argv(run_id, tmp_path / "run", "--listen", endpoint, iterations=500, workers=1,
                                                        config=slow_quadratic(tmp_path)))
    browser = Browser(tmp_path / "chromium-profile", width=1400, height=1000)
    try:
        page = open_page(browser, f"{url}runs/{run_id}", "run")
        wait_for("the live run with its stop button", lambda: stop_ui(browser, page)["shown"] and
                 page_state(browser, page, run_id)["charts"]["cost"]["points"] >= 2, 90)
        ui = stop_ui(browser, page)
        assert (ui["label"], ui["disabled"], ui["note"], ui["state"]) == ("stop run", False, None, "running")
        # Cancelled: nothing is asked of the run.
        press_stop(browser, page, confirm=False)
        time.sleep(1.5)
        ui = stop_ui(browser, page)
        assert run_id in ui["asked"] and "next iteration boundary" in ui["asked"]
        assert ui["note"] is None and ui["label"] == "stop run"
        assert get_json(f"{url}api/runs/{run_id}")["summary"]["stop_requested"] is None
        assert coord.poll() is None
        # Confirmed: the run is asked, says so on the page, and ends at an iteration boundary.
        press_stop(browser, page, confirm=True)
        ui = wait_for("the stop requested on the page", lambda: (u := stop_ui(browser, page))["note_state"] == "requested" and u, 20)
        assert ui["note"].startswith("stop requested by dashboard (stop button of the dashboard): the run ends at its next iteration boundary")
        assert ui["disabled"] and ui["label"] == "stop requested"
        browser.screenshot(page, tmp_path / "dashboard-stop.png")
        assert coord.wait(90) == 0, procs.text("coordinator")
        wait_for("the run finished on the page", lambda: stop_ui(browser, page)["state"] == "finished", 20)
        ui = stop_ui(browser, page)
        assert not ui["shown"] and ui["note"] is None  # a finished run has nothing to stop
        browser.screenshot(page, tmp_path / "dashboard-stopped.png")
    finally:
        browser.close()
    final = json.loads((tmp_path / "run" / "final_policy.json").read_text())
    records = jsonl(tmp_path / "run" / "progress.jsonl")
    assert final["stopped_by"]["stop_requested"] is True and final["stopped_by"]["max_iterations"] is False
    assert final["iteration"] == records[-1]["iteration"] < 499  # at a boundary: its last reported batch
    events = jsonl(tmp_path / "run" / "events.jsonl")
    assert [e["detail"] for e in events if e["event"] == "stop_requested"] == [{"by": "dashboard", "reason": "stop button of the dashboard"}]
    assert get_json(f"{url}api/runs/{run_id}")["summary"]["stopped_by"]["stop_requested"] is True
    # Nothing to stop any more: said, not done.
    req = urllib.request.Request(f"{url}api/runs/{run_id}/stop", data=b"{}", method="POST")
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(req, timeout=5)
    assert e.value.code == 409 and "not live" in json.loads(e.value.read())["error"]


def test_the_stop_endpoint_refuses_a_bad_body_and_a_run_that_is_not_live(tmp_path):
    """POST /api/runs/<run>/stop in this process (no browser, no bus): 400 for a bad body, 409 for a
    run not live (here: one on disk only), never a crash."""
    require_extra()
    from coordinator.dashboard.server import serve

    run = tmp_path / "runs" / "r1"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"config": {"run_id": "r1", "max_iterations": 5}}))
    (run / "progress.jsonl").write_text(json.dumps(progress(0, 30.0)) + "\n")
    ready, stop = [], threading.Event()
    thread = threading.Thread(target=serve, args=("127.0.0.1:0", [f"tcp/127.0.0.1:{free_port()}"], None, tmp_path / "runs"),
                              kwargs={"on_ready": ready.append, "stop": stop}, daemon=True)
    thread.start()
    try:
        url = wait_for("the server", lambda: ready and ready[0], 20)

        def post(path: str, body: bytes) -> tuple[int, dict]:
            req = urllib.request.Request(url + path, data=body, method="POST", headers={"Content-Type": "application/json"})
            try:
                with urllib.request.urlopen(req, timeout=10) as r:
                    return r.status, json.loads(r.read())
            except urllib.error.HTTPError as e:
                return e.code, json.loads(e.read())

        assert post("api/runs/r1/stop", b"not json")[0] == 400
        assert post("api/runs/r1/stop", json.dumps({"reason": "x" * 513}).encode())[0] == 400
        code, body = post("api/runs/r1/stop", b"{}")
        assert code == 409 and body["error"].startswith("run 'r1' is not live (coordinator not seen after iteration 0")
        code, body = post("api/runs/nobody/stop", b"")
        assert code == 409 and "not live (not seen)" in body["error"]
        assert json.loads(urllib.request.urlopen(url + "api/runs", timeout=5).read())["runs"][0]["run"] == "r1"  # still serving
    finally:
        stop.set()
        thread.join(15)


@pytest.mark.slow
@pytest.mark.timeout(240)
@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed: cannot make the certificates")
def test_on_the_secure_profile_the_observers_stop_is_refused_and_the_operators_ends_the_run(procs, tmp_path):
    """Two dashboards on one secure run (the coordinator is the router of router-secure.json5): the
    observer's stop button says the stop was refused, the page and the run go on; the operator's
    ends the run at an iteration boundary."""
    require_extra()
    require_chromium()
    certs = tmp_path / "certs"
    subprocess.run(["bash", str(ROOT / "deploy" / "certs" / "make-certs.sh"), "--observer", "--operator", str(certs)],
                   check=True, capture_output=True, timeout=60)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    run_id = "dash-sec-stop-" + uuid.uuid4().hex[:6]
    as_observer = start_named_dashboard(procs, "observer", "--connect", endpoint, "--zenoh-config",
                                        str(secure_profile("observer-secure.json5", certs, tmp_path)))
    as_operator = start_named_dashboard(procs, "operator", "--connect", endpoint, "--zenoh-config",
                                        str(secure_profile("operator-secure.json5", certs, tmp_path)))
    coord = procs.start("coordinator", coordinator_argv(run_id, tmp_path / "run", "--listen", endpoint, "--zenoh-config",
                                                        str(secure_profile("router-secure.json5", certs, tmp_path)), iterations=500,
                                                        workers=0, config=slow_quadratic(tmp_path)))
    procs.start("worker", worker_argv(run_id, "--connect", endpoint, "--zenoh-config", str(secure_profile("worker-secure.json5", certs, tmp_path))))
    browser = Browser(tmp_path / "chromium-profile", width=1400, height=1000)
    try:
        pages = {}
        for name, url in (("observer", as_observer), ("operator", as_operator)):
            pages[name] = open_page(browser, f"{url}runs/{run_id}", "run")
            wait_for(f"the live run on the {name}'s dashboard", lambda p=pages[name]: stop_ui(browser, p)["shown"], 90)
        # The observer asks: the router drops its request, the page says so and keeps going.
        press_stop(browser, pages["observer"], confirm=True)
        ui = wait_for("the refusal on the observer's page", lambda: (u := stop_ui(browser, pages["observer"]))["note_state"] == "refused" and u, 30)
        assert ui["note"].startswith(f"stop refused: access denied: run '{run_id}' is on the bus (its status answers) but no stop "
                                     "request of this identity reaches it; the router's access control lets only the operator identity stop runs")
        assert not ui["disabled"] and ui["label"] == "stop run" and ui["state"] == "running"
        browser.screenshot(pages["observer"], tmp_path / "dashboard-stop-refused.png")
        seen = len(jsonl(tmp_path / "run" / "progress.jsonl"))
        wait_for("the run going on", lambda: len(jsonl(tmp_path / "run" / "progress.jsonl")) >= seen + 2, 60)
        assert coord.poll() is None
        assert get_json(f"{as_observer}api/runs")["runs"][0]["state"] == "running"  # the observer's dashboard still serves
        assert get_json(f"{as_operator}api/runs/{run_id}")["summary"]["stop_requested"] is None
        # The operator asks: the run ends at its next iteration boundary.
        press_stop(browser, pages["operator"], confirm=True)
        wait_for("the stop on the operator's page", lambda: stop_ui(browser, pages["operator"])["note_state"] == "requested", 30)
        assert coord.wait(90) == 0, procs.text("coordinator")
    finally:
        browser.close()
    final = json.loads((tmp_path / "run" / "final_policy.json").read_text())
    assert final["stopped_by"]["stop_requested"] is True and final["iteration"] < 499
    assert final["iteration"] == jsonl(tmp_path / "run" / "progress.jsonl")[-1]["iteration"]
    events = jsonl(tmp_path / "run" / "events.jsonl")
    assert [e["detail"]["by"] for e in events if e["event"] == "stop_requested"] == ["dashboard"]
