"""Load benchmark: hundreds of concurrent lightweight workers against one coordinator (issue 6, item 4).

    python bench/bench_load.py [--workers 200] [--procs 4] [-M 2000] [--iterations 5] [--json out.json]

The coordinator is `props-coord start` (a subprocess: its CPU is its own, read with os.wait4 and
sampled from /proc while it runs). The workers are the real rollout_worker.worker.Worker, one
Zenoh session and one liveliness token each, run as threads in a few spawned processes (so 200
workers need 200 client sessions but not 200 Python interpreters). The task is the synthetic
quadratic (about 30 us per rollout, gains and contexts drawn as on any worker): the coordinator,
not the simulation, is what is loaded.

Reported: every sample accounted for (the coordinator's ledger: M accepted per iteration; the
workers' acknowledgements: accepted samples summed over all workers = M x iterations), the lease
round trip as the workers see it (p50/p99/max, leases and waits separately), the submit round trip,
and the coordinator's CPU (total, per 1000 samples, mean utilisation of one core) and peak memory.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from common import free_port, machine  # noqa: E402  (bench/, the script's own folder)

from protocol import Lease, Wait, decode  # noqa: E402
from rollout_worker.worker import Worker, WorkerConfig  # noqa: E402

CLK = os.sysconf("SC_CLK_TCK")


class TimedWorker(Worker):
    """The real worker, timing each query it makes (lease and submit round trips)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.lease_rtt: list[float] = []
        self.wait_rtt: list[float] = []
        self.submit_rtt: list[float] = []
        self.silent = 0  # queries nobody answered, once the coordinator had answered this worker once
        self.answered = False

    def _ask(self, session, key, payload, meanwhile=None):
        spent = [0.0]  # the work done while the query is out is not its round trip

        def timed():
            t0 = time.perf_counter()
            meanwhile()
            spent[0] = time.perf_counter() - t0

        t = time.perf_counter()
        got = super()._ask(session, key, payload, timed if meanwhile is not None else None)
        dt = time.perf_counter() - t - spent[0]
        if got is None:
            self.silent += self.answered
            return got
        self.answered = True
        if key.endswith("/lease"):
            try:
                msg = decode(got[1], Lease, Wait)
            except Exception:
                msg = None
            (self.lease_rtt if isinstance(msg, Lease) else self.wait_rtt).append(dt)
        elif key.endswith("/submit"):
            self.submit_rtt.append(dt)
        return got


def worker_process(endpoint: str, run_id: str, prefix: str, threads: int, out: mp.Queue) -> None:
    import logging

    logging.basicConfig(level=logging.ERROR)
    workers = [TimedWorker(WorkerConfig(connect=(endpoint,), run=run_id, worker_id=f"{prefix}-{i}", exit_when_done=True,
                                        link_lease_ms=5000, request_timeout_s=10.0)) for i in range(threads)]
    codes = [None] * threads

    def serve(i):
        codes[i] = workers[i].run()

    ts = [threading.Thread(target=serve, args=(i,), daemon=True) for i in range(threads)]
    for t in ts:
        t.start()
        time.sleep(0.005)  # stagger session opens a little
    for t in ts:
        t.join()
    out.put({
        "prefix": prefix,
        "codes": codes,
        "stats": [w.stats for w in workers],
        "lease_rtt": [x for w in workers for x in w.lease_rtt],
        "wait_rtt": [x for w in workers for x in w.wait_rtt],
        "submit_rtt": [x for w in workers for x in w.submit_rtt],
        "silent": sum(w.silent for w in workers),
        "rusage": tuple(resource.getrusage(resource.RUSAGE_SELF)[:2]),
    })


def cpu_seconds(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / CLK
    except (OSError, IndexError, ValueError):
        return None


def pct(xs, q):
    return float(np.percentile(np.asarray(xs) * 1e3, q)) if xs else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workers", type=int, default=200, help="concurrent workers (sessions) in all")
    ap.add_argument("--procs", type=int, default=4, help="processes the workers are spread over")
    ap.add_argument("-M", type=int, default=2000, help="samples per batch")
    ap.add_argument("--iterations", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="write the figures as JSON here")
    args = ap.parse_args()

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run_id = "load-" + uuid.uuid4().hex[:6]
    tmp = Path(tempfile.mkdtemp(prefix="props-load-"))
    run_dir = tmp / "run"
    toml = tmp / "run.toml"
    toml.write_text("\n".join([
        'task = "quadratic"', 'algorithm = "props"', f"M = {args.M}", "L = 3", f"seed = {args.seed}",
        f"max_iterations = {args.iterations}", "bound_threshold = 1e-9", f'run_id = "{run_id}"', f'listen = ["{endpoint}"]',
        "local_workers = 0", "link_lease_ms = 5000",
    ]) + "\n")
    print(f"machine: {machine()}")
    print(f"load: {args.workers} workers (one alone in a process, the others in {args.procs} processes), M = {args.M}, "
          f"{args.iterations} iterations, quadratic task")

    # Workers first: their sessions wait for the router, so all of them join when the coordinator
    # comes up (a thundering herd, as when a fleet is restarted) instead of trickling in.
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    # One worker runs alone in its own process: its round trips are the coordinator's, without the
    # GIL contention of the 50-odd worker threads that share each of the other processes.
    many = args.workers - 1
    per = [1] + [many // args.procs + (1 if p < many % args.procs else 0) for p in range(args.procs)]
    procs = [ctx.Process(target=worker_process, args=(endpoint, run_id, "solo" if p == 0 else f"w{p}", n, out), daemon=True)
             for p, n in enumerate(per)]
    for p in procs:
        p.start()
    time.sleep(many * 0.005 / args.procs + 1.0)
    t0 = time.monotonic()
    coord = subprocess.Popen([sys.executable, "-m", "coordinator.cli", "start", "--config", str(toml), "--run-dir", str(run_dir),
                              "--no-display"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    # Sample the coordinator's CPU while it runs; read its stdout (one JSON line per iteration).
    samples = []
    stop_sampling = threading.Event()

    def sample():
        while not stop_sampling.is_set():
            samples.append((time.monotonic() - t0, cpu_seconds(coord.pid)))
            stop_sampling.wait(0.25)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    stdout_lines = []
    for line in coord.stdout:
        stdout_lines.append(line)
        if line.startswith("{"):
            rec = json.loads(line)
            print(f"  iteration {rec['iteration']}: {rec['workers']} workers, batch {rec['batch_wall_s']:.2f} s, "
                  f"{rec['rollouts_per_s']:.0f} rollouts/s, leases {rec['leases']}", flush=True)
    _, status, ru = os.wait4(coord.pid, 0)
    coord.returncode = os.waitstatus_to_exitcode(status)
    wall = time.monotonic() - t0
    stop_sampling.set()
    err = coord.stderr.read()
    results = []
    for _ in procs:
        try:
            results.append(out.get(timeout=60))
        except Exception as e:
            print(f"a worker process did not report: {type(e).__name__} {e}", file=sys.stderr)
            break
    for p in procs:
        p.join(10)
        if p.is_alive():
            p.kill()
    if coord.returncode != 0:
        print(err[-3000:], file=sys.stderr)
        print(f"coordinator exited {coord.returncode}", file=sys.stderr)
        return 1

    progress = [json.loads(x) for x in (run_dir / "progress.jsonl").read_text().splitlines()]
    solo = next((r for r in results if r["prefix"] == "solo"), None)
    stats = [s for r in results for s in r["stats"]]
    lease_rtt = [x for r in results for x in r["lease_rtt"]]
    wait_rtt = [x for r in results for x in r["wait_rtt"]]
    submit_rtt = [x for r in results for x in r["submit_rtt"]]
    accepted_by_workers = sum(s["samples"] for s in stats)
    total = args.M * args.iterations
    ledger_ok = [r["leases"]["accepted"] for r in progress] == [args.M * (i + 1) for i in range(args.iterations)]
    cpu_total = ru.ru_utime + ru.ru_stime
    collect = sum(r["batch_wall_s"] for r in progress)
    pts = [(t, c) for t, c in samples if c is not None]
    windows = [(c2 - c1) / (t2 - t1) for (t1, c1) in pts for (t2, c2) in pts if 1.0 <= t2 - t1 < 1.3]
    fig = {
        "machine": machine(),
        "workers": args.workers, "procs": args.procs, "M": args.M, "iterations": args.iterations,
        "workers_reported": len(stats), "workers_exit_codes": sorted({c for r in results for c in r["codes"]}),
        "workers_seen_by_coordinator": [r["workers"] for r in progress],
        "samples": total, "accepted_in_ledger": progress[-1]["leases"]["accepted"], "ledger_M_per_iteration": ledger_ok,
        "accepted_acknowledged_to_workers": accepted_by_workers,
        "leases": progress[-1]["leases"], "rejected": progress[-1]["rejected"],
        "wall_s": wall, "collect_wall_s": collect, "rollouts_per_s_in_batches": total / collect,
        "rollouts_per_s_steady": (args.M * (len(progress) - 1) / sum(r["batch_wall_s"] for r in progress[1:])) if len(progress) > 1 else None,
        "update_and_report_s_per_iteration": float(np.mean(np.diff([r["elapsed_s"] for r in progress]) - [r["batch_wall_s"] for r in progress[1:]])) if len(progress) > 1 else None,
        "lease_rtt_ms": {"n": len(lease_rtt), "p50": pct(lease_rtt, 50), "p99": pct(lease_rtt, 99), "max": pct(lease_rtt, 100)},
        "wait_rtt_ms": {"n": len(wait_rtt), "p50": pct(wait_rtt, 50), "p99": pct(wait_rtt, 99), "max": pct(wait_rtt, 100)},
        "submit_rtt_ms": {"n": len(submit_rtt), "p50": pct(submit_rtt, 50), "p99": pct(submit_rtt, 99), "max": pct(submit_rtt, 100)},
        "solo_lease_rtt_ms": {"n": len(solo["lease_rtt"]), "p50": pct(solo["lease_rtt"], 50), "p99": pct(solo["lease_rtt"], 99),
                              "max": pct(solo["lease_rtt"], 100)} if solo else None,
        "solo_submit_rtt_ms": {"n": len(solo["submit_rtt"]), "p50": pct(solo["submit_rtt"], 50), "p99": pct(solo["submit_rtt"], 99),
                               "max": pct(solo["submit_rtt"], 100)} if solo else None,
        "unanswered_queries": sum(r["silent"] for r in results),
        "coordinator_cpu_s": cpu_total, "coordinator_cpu_ms_per_1000_samples": 1e3 * cpu_total / (total / 1000),
        "coordinator_cpu_util_of_one_core": cpu_total / wall, "coordinator_peak_cpu_util_1s": max(windows, default=None),
        "coordinator_maxrss_mib": ru.ru_maxrss / 1024,
        "worker_processes_cpu_s": sum(a + b for r in results for a, b in [r["rusage"]]),
    }
    ok = ledger_ok and accepted_by_workers == total and len(stats) == args.workers
    print(f"every sample accounted for: {ok} (ledger {fig['accepted_in_ledger']}/{total}, M per iteration: {ledger_ok}; "
          f"acknowledged to workers {accepted_by_workers}/{total}; {len(stats)}/{args.workers} workers reported)")
    print(f"leases: {fig['leases']}; refusals: {fig['rejected'] or 'none'}; unanswered queries: {fig['unanswered_queries']}")
    print(f"coordinator saw {max(fig['workers_seen_by_coordinator'])} workers at most")
    for name, what in (("lease_rtt_ms", "lease (all workers)"), ("wait_rtt_ms", "wait (all workers)"), ("submit_rtt_ms", "submit (all workers)"),
                       ("solo_lease_rtt_ms", "lease (worker alone in its process)"), ("solo_submit_rtt_ms", "submit (worker alone in its process)")):
        d = fig[name]
        if d:
            print(f"{what:>38} round trip: n = {d['n']}, p50 {d['p50']:.2f} ms, p99 {d['p99']:.2f} ms, max {d['max']:.1f} ms")
    print(f"coordinator CPU: {cpu_total:.2f} s over {wall:.1f} s wall ({100 * fig['coordinator_cpu_util_of_one_core']:.0f}% of one core on average, "
          f"{100 * (fig['coordinator_peak_cpu_util_1s'] or float('nan')):.0f}% in its busiest second), "
          f"{fig['coordinator_cpu_ms_per_1000_samples']:.1f} ms per 1000 samples, peak RSS {fig['coordinator_maxrss_mib']:.0f} MiB; "
          f"batches collected at {fig['rollouts_per_s_in_batches']:.0f} rollouts/s "
          f"({fig['rollouts_per_s_steady'] or float('nan'):.0f} after the first), update and report {fig['update_and_report_s_per_iteration'] or float('nan'):.2f} s per iteration")
    if args.json:
        args.json.write_text(json.dumps(fig, indent=2) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
