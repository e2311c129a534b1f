"""`props-coord dashboard`: its data model, and the page in a real browser on real runs.

The browser test starts `props-coord dashboard` with --runs (a run that finished before it) and
--connect (the router of a run that starts after it), opens the page in Debian's headless Chromium
driven over the DevTools protocol (a pipe: no websocket client, no browser download), and reads
what the page plotted (window.PROPS_DASHBOARD, the charts' data-points) while iterations arrive;
then every number of both runs is held to their progress.jsonl. The secure test follows a run
through router-secure.json5 with the observer's profile.

The screenshot is written to the test's temporary directory; with PROPS_UPDATE_SCREENSHOT=1 also
to docs/dashboard.png (the README's picture).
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
import urllib.request
import uuid
from pathlib import Path

import pytest

from helpers import free_port

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
SCREENSHOT = ROOT / "docs" / "dashboard.png"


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

    def screenshot(self, session: str, path: Path) -> Path:
        """The whole page, however long."""
        height = max(self.height, int(self.evaluate(session, "document.documentElement.scrollHeight")))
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


def assert_page_equals_progress(browser: Browser, page: str, run_id: str, records: list[dict]) -> None:
    """What the page received, plotted and shows for a run is what its progress.jsonl says."""
    got = browser.evaluate(page, f"""(() => {{
        const r = PROPS_DASHBOARD.runs[{json.dumps(run_id)}];
        const tile = f => {{ const v = r.card.querySelector(`.tile[data-field="${{f}}"] .v`); return [v.textContent, v.dataset.value]; }};
        return {{rows: r.rows, plotted: r.plotted, points: [...r.card.querySelectorAll('.chart')].map(c => +c.dataset.points),
                 tiles: Object.fromEntries(["iterations", "cost_mean", "bound_cost", "predicted", "collision_rate", "bound_collision",
                                            "workers", "rollouts_per_s"].map(f => [f, tile(f)]))}};
    }})()""")
    b = records[-1]["b"]
    n = len(records)
    assert [r["it"] for r in got["rows"]] == [r["iteration"] for r in records] == list(range(n))
    for row, rec in zip(got["rows"], records):  # exact: JSON floats round-trip through the page
        assert row["cost_mean"] == rec["cost"]["mean"] and row["collision_rate"] == rec["collision_rate"]
        assert (row["bound_cost"], row["bound_collision"]) == (rec["bound"]["cost"], rec["bound"]["collision"])
        assert row["predicted"] == rec["predicted_bound"] and row["mu"] == rec["policy"]["mu"]
        assert row["sigma"] == [abs(v) for v in rec["policy"]["factor"]]  # diagonal policy
        assert (row["workers"], row["rollouts_per_s"]) == (rec["workers"], rec["rollouts_per_s"])
    assert got["points"] == [n] * 5
    cost, collision = got["plotted"]["cost"], got["plotted"]["collision"]
    assert cost[0] == list(range(n)) and cost[1] == [r["cost"]["mean"] for r in records]
    # Bounds are drawn clipped at the trivial value, with a marker where vacuous; none is undefined here.
    assert cost[2] == [min(r["bound"]["cost"], b) for r in records]
    assert cost[4] == [b if r["bound"]["cost"] >= b else None for r in records]
    assert collision[2] == [min(r["bound"]["collision"], 1.0) for r in records]
    assert got["plotted"]["mu"][1:] == [[r["policy"]["mu"][i] for r in records] for i in range(len(records[0]["policy"]["mu"]))]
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


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_page_plots_a_live_run_as_it_goes_and_a_finished_run_as_its_progress_jsonl(procs, tmp_path):
    require_extra()
    require_chromium()
    tag = uuid.uuid4().hex[:6]
    done_id, live_id = f"dash-done-{tag}", f"dash-live-{tag}"
    runs, live_dir = tmp_path / "runs", tmp_path / "live" / live_id
    # A: finishes before anything looks at it; only its directory will show it.
    done = procs.start("done", coordinator_argv(done_id, runs / done_id, "--listen", f"tcp/127.0.0.1:{free_port()}", iterations=6, workers=1))
    # B: slow rollouts (a busy loop in the quadratic task) so that the page sees it grow; its directory is not under --runs:
    # what the page shows of it came over the bus.
    live_ep = f"tcp/127.0.0.1:{free_port()}"
    slow = tmp_path / "slow.toml"
    slow.write_text("[task_params]\nwork = 30000\n")
    url = start_dashboard(procs, "--connect", live_ep, "--runs", str(runs))
    live = procs.start("live", coordinator_argv(live_id, live_dir, "--listen", live_ep, iterations=16, workers=0, config=slow,
                                                    seed=11))
    browser = Browser(tmp_path / "chromium-profile", width=1400, height=1000)
    try:
        page = browser.open(url)
        # The worker starts once the dashboard has the run (its subscribers are in place): every record goes by it.
        wait_for("the live run on the dashboard", lambda: run_state(url, live_id) == "running", 40)
        procs.start("worker", worker_argv(live_id, "--connect", live_ep))

        def points(run_id: str) -> int:
            return browser.evaluate(page, f"""(() => {{ const r = PROPS_DASHBOARD.runs[{json.dumps(run_id)}];
                return r && r.card.open ? +r.card.querySelector('.chart[data-chart="cost"]').dataset.points : 0; }})()""")

        first = wait_for("the first plotted iterations", lambda: points(live_id) >= 2 and points(live_id), 60)
        later = wait_for("more plotted iterations", lambda: points(live_id) >= first + 3 and points(live_id), 60)
        assert later > first
        seen = browser.evaluate(page, f"PROPS_DASHBOARD.runs[{json.dumps(live_id)}].rows.length")
        assert seen >= later  # the same page, never reloaded: it grew as iterations came
        wait_for("a longer series for the picture", lambda: points(live_id) >= 10, 60)
        shot = browser.screenshot(page, tmp_path / "dashboard.png")
        if os.environ.get("PROPS_UPDATE_SCREENSHOT") == "1":
            shutil.copyfile(shot, SCREENSHOT)

        assert done.wait(60) == 0, procs.text("done")
        assert live.wait(90) == 0, procs.text("live")
        for run_id in (done_id, live_id):
            finished = f"(PROPS_DASHBOARD.runs[{json.dumps(run_id)}] || {{}}).summary?.state === 'finished'"
            wait_for(f"{run_id} finished on the page", lambda js=finished: browser.evaluate(page, js), 20)
        wait_for("the live run's certificate on the page", lambda: browser.evaluate(
            page, f"!!PROPS_DASHBOARD.runs[{json.dumps(live_id)}].summary.certificate"), 10)
        time.sleep(1.5)  # one more poll: the last record and state are drawn
        for run_id, run_dir in ((done_id, runs / done_id), (live_id, live_dir)):
            records = jsonl(run_dir / "progress.jsonl")
            assert get_json(f"{url}api/runs/{run_id}/progress") == records
            assert_page_equals_progress(browser, page, run_id, records)
            summary = browser.evaluate(page, f"PROPS_DASHBOARD.runs[{json.dumps(run_id)}].summary")
            assert summary["source"] == ("dir" if run_id == done_id else "bus")
            assert summary["stopped_by"] == {"bound_threshold": False, "max_iterations": True}
            cert = json.loads((run_dir / "certificate.json").read_text())
            assert [t["cost_bound"] for t in summary["certificate"]["targets"]] == [t["cost_bound"] for t in cert["targets"]]
            texts = browser.evaluate(page, f"[...PROPS_DASHBOARD.runs[{json.dumps(run_id)}].card.querySelectorAll('.cert')].map(e => e.textContent)")
            assert texts == [t["text"] for t in cert["targets"]]
        assert get_json(url + "api/runs")["unreadable"] == 0
    finally:
        browser.close()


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
