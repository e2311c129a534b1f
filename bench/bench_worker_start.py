"""Benchmark: a `props-worker` joining a running run, from launch to its first accepted result, and its memory.

    python bench/bench_worker_start.py [--task car] [--trials 3] [--warm-cache] [--baseline DIR] [--json out.json]

A coordinator (`props-coord start`, a subprocess) serves a run on loopback (car, M = 300). Then, one
at a time, a real `props-worker --connect EP --run ID` is launched and timed until the coordinator
accepts its first result; the run advances while each trial's worker serves. The coordinator is
the real one with a probe added: Serving.on_submit is wrapped to print the moment a worker's
first result is accepted (CLOCK_MONOTONIC is system wide, so both processes read the same clock).
No local workers by default (--local-workers): with a fast worker already serving, the joining
worker's first lease also waits on how the coordinator splits the batch (up to seconds, measured),
which is not the worker's start.

Cases, interleaved trial by trial:
  fresh   NUMBA_CACHE_DIR is a new empty directory: the host has never compiled the kernels
  warm    NUMBA_CACHE_DIR is the directory a fresh trial filled: every later start on that host
  built   (--warm-cache) the directory `props-worker --warm-cache` filled before the launch: a new
          host that ran the install step once
  before fresh / before warm (--baseline DIR) the same with DIR's code first on the worker's path
          (an export of an earlier commit), beside this checkout's, so that both see the same load
For each: seconds from launch to the first accepted result, peak RSS (VmHWM of /proc/<pid>/status)
of the simulation process and of its launcher after --settle seconds of serving, and which heavy
packages (scipy, torch, matplotlib, typer, rich, PIL, cma) have a file mapped into the simulation
process (their compiled modules were imported). The machine line gives the load average; each
trial prints the load when it ended.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from common import free_port, machine  # noqa: E402  (bench/, the script's own folder)

HEAVY = ("scipy", "torch", "matplotlib", "typer", "rich", "PIL", "cma")

# The coordinator, unchanged but for a probe on its submit handler.
COORDINATOR = r"""
import json, sys, time
from coordinator import run as R, serving as S
seen = set()
orig = S.Serving.on_submit
def probe(self, request):
    orig(self, request)
    w = self.state.workers
    new = (w.working | w.working_before) - seen
    for name in new:
        seen.add(name)
        print("BENCH " + json.dumps({"accepted": name, "t": time.monotonic()}), flush=True)
S.Serving.on_submit = probe
publish = R.Coordinator.publish
def published(self, *a, **k):
    publish(self, *a, **k)
    print("BENCH " + json.dumps({"published": self.current.it, "t": time.monotonic()}), flush=True)
R.Coordinator.publish = published
from coordinator.cli import main
sys.argv = ["props-coord"] + sys.argv[1:]
main()
"""


def children(pid: int) -> list[int]:
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def status_kib(pid: int, field: str) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def heavy_mapped(pid: int) -> list[str]:
    """Heavy packages with a file mapped into the process (their extension modules are imported)."""
    try:
        maps = Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return []
    return sorted(h for h in HEAVY if f"/site-packages/{h}/" in maps or f"/site-packages/{h}.libs/" in maps)


class Coordinator:
    def __init__(self, task: str, local_workers: int, M: int) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.run_id = f"start-{uuid.uuid4().hex[:6]}"
        self.tmp = Path(tempfile.mkdtemp(prefix="props-start-"))
        cmd = [sys.executable, "-c", COORDINATOR, "start", "--task", task, "-M", str(M), "--max-iterations", "100000",
               "--bound-threshold", "1e-9", "--certify-samples", "0", "--run-id", self.run_id, "--run-dir", str(self.tmp / "run"),
               "--listen", self.endpoint, "--local-workers", str(local_workers), "--no-display"]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        self.accepted: dict[str, float] = {}
        self.iterations = 0
        self.published = 0
        self._cv = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            with self._cv:
                if line.startswith("BENCH "):
                    rec = json.loads(line[6:])
                    if "accepted" in rec:
                        self.accepted.setdefault(rec["accepted"], rec["t"])
                    else:
                        self.published += 1
                elif line.startswith("{"):
                    self.iterations += 1
                self._cv.notify_all()

    def wait(self, pred, timeout: float) -> bool:
        with self._cv:
            return self._cv.wait_for(pred, timeout)

    def close(self) -> None:
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        shutil.rmtree(self.tmp, ignore_errors=True)


def worker_command() -> list[str]:
    exe = Path(sys.executable).with_name("props-worker")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "rollout_worker.cli"]


def tree_env(cache: Path, tree: Path | None) -> dict:
    """The worker's environment: its numba cache, and `tree` first on its path (a baseline's code)."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    if tree is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(tree)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    return env


def trial(coord: Coordinator, case: str, cache: Path, settle: float, timeout: float, tree: Path | None = None) -> dict:
    wid = f"bench-{case.replace(' ', '-')}-{uuid.uuid4().hex[:4]}"
    env = tree_env(cache, tree)
    t0 = time.monotonic()
    launcher = subprocess.Popen(worker_command() + ["--connect", coord.endpoint, "--run", coord.run_id, "--id", wid],
                                env=env, cwd=coord.tmp, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ok = coord.wait(lambda: wid in coord.accepted, timeout)
    first = coord.accepted.get(wid, float("nan")) - t0
    if ok:
        time.sleep(settle)  # serve a few leases: the peak of steady work, not of start-up alone
    kids = children(launcher.pid)
    sim = kids[0] if kids else None
    row = {
        "case": case, "worker": wid, "first_result_s": first if ok else None,
        "sim_peak_rss_mib": (status_kib(sim, "VmHWM") or 0) / 1024 if sim else None,
        "launcher_peak_rss_mib": (status_kib(launcher.pid, "VmHWM") or 0) / 1024,
        "heavy_mapped": heavy_mapped(sim) if sim else None,
    }
    row["total_peak_rss_mib"] = (row["sim_peak_rss_mib"] or 0) + row["launcher_peak_rss_mib"]
    launcher.send_signal(signal.SIGTERM)
    try:
        launcher.wait(10)
    except subprocess.TimeoutExpired:
        launcher.kill()
        launcher.wait()
    return row


def warm_cache(cache: Path) -> float:
    """`props-worker --warm-cache` into `cache`; its wall time."""
    t = time.monotonic()
    subprocess.run(worker_command() + ["--warm-cache"], env=tree_env(cache, None), cwd=cache, check=True, stdout=subprocess.DEVNULL)
    return time.monotonic() - t


def summary(rows: list[dict], case: str) -> dict | None:
    mine = [r for r in rows if r["case"] == case and r["first_result_s"] is not None]
    if not mine:
        return None
    med = lambda k: statistics.median(r[k] for r in mine)  # noqa: E731
    return {"case": case, "trials": len(mine), "first_result_s_median": med("first_result_s"),
            "first_result_s_all": [round(r["first_result_s"], 3) for r in mine],
            "sim_peak_rss_mib_median": med("sim_peak_rss_mib"), "launcher_peak_rss_mib_median": med("launcher_peak_rss_mib"),
            "total_peak_rss_mib_median": med("total_peak_rss_mib"), "heavy_mapped": mine[-1]["heavy_mapped"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="car")
    ap.add_argument("--trials", type=int, default=3, help="trials per case")
    ap.add_argument("--local-workers", type=int, default=0,
                    help="workers already serving the run (default 0: the new worker alone, so that its time is its own start, "
                         "not the wait for a lease a faster worker holds)")
    ap.add_argument("-M", type=int, default=300)
    ap.add_argument("--settle", type=float, default=2.0, help="seconds of serving before the memory is read")
    ap.add_argument("--timeout", type=float, default=120.0)
    ap.add_argument("--warm-cache", action="store_true", help="also the case 'built': props-worker --warm-cache ran first")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="a tree whose rollout_worker/ (and props/, protocol/) the 'before' worker runs, interleaved with "
                         "this checkout's: e.g. git archive HEAD~1 rollout_worker props protocol | tar -x -C /tmp/before")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    print(f"machine: {machine()}")
    coord = Coordinator(args.task, args.local_workers, args.M)
    rows: list[dict] = []
    caches: list[Path] = []
    try:
        if not coord.wait(lambda: coord.published >= 1 and (coord.iterations >= 2 or args.local_workers == 0), 120):
            print("the run did not start", file=sys.stderr)
            return 1
        trees = [("", None)] + ([("before ", args.baseline)] if args.baseline else [])
        warm: dict[str, Path] = {}
        for _ in range(args.trials):
            for label, tree in trees:  # interleaved: the same machine load for both
                fresh = Path(tempfile.mkdtemp(prefix="numba-fresh-"))
                caches.append(fresh)
                done = [trial(coord, label + "fresh", fresh, args.settle, args.timeout, tree)]
                warm.setdefault(label, fresh)
                done.append(trial(coord, label + "warm", warm[label], args.settle, args.timeout, tree))
                if args.warm_cache and tree is None:
                    built = Path(tempfile.mkdtemp(prefix="numba-built-"))
                    caches.append(built)
                    build_s = warm_cache(built)
                    done.append({**trial(coord, "built", built, args.settle, args.timeout), "warm_cache_s": build_s})
                for r in done:
                    if r["first_result_s"] is None or r["sim_peak_rss_mib"] is None:
                        print(f"  {r['case']:12s} no result within {args.timeout:.0f} s (simulation process found: "
                              f"{r['sim_peak_rss_mib'] is not None})", flush=True)
                        continue
                    print(f"  {r['case']:12s} first result {r['first_result_s']:.3f} s, "
                          f"simulation process peak RSS {r['sim_peak_rss_mib']:.0f} MiB, launcher {r['launcher_peak_rss_mib']:.0f} MiB, "
                          f"heavy packages mapped: {r['heavy_mapped'] or 'none'}"
                          + (f" (warm-cache step {r['warm_cache_s']:.1f} s)" if r.get("warm_cache_s") else "")
                          + f", load {os.getloadavg()[0]:.2f}", flush=True)
                rows.extend(done)
    finally:
        coord.close()
        for c in caches:
            shutil.rmtree(c, ignore_errors=True)
    cases = [s for s in (summary(rows, c) for c in ("before fresh", "before warm", "fresh", "warm", "built")) if s]
    print(f"machine after: load average {os.getloadavg()[0]:.2f}")
    print(f"{'case':12s} {'first result (median)':>22s} {'sim RSS':>8s} {'+launcher':>10s}  trials")
    for s in cases:
        print(f"{s['case']:12s} {s['first_result_s_median']:19.2f} s {s['sim_peak_rss_mib_median']:5.0f} MiB {s['total_peak_rss_mib_median']:6.0f} MiB  "
              f"{s['first_result_s_all']}")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine(), "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}, "rows": rows,
                                         "summary": cases}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
