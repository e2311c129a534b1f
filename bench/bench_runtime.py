"""Runtime benchmark (issue 4): how much of the machine a run turns into rollouts, and how fast the
coordinator takes results. Run by hand:

    python bench/bench_runtime.py [--workers W] [-M 300] [--iterations 1000] [--part a|b|both] [--json out.json]

(a) Efficiency. `props-coord start --task car -M 300 --local-workers W` end to end (a subprocess,
    from launch to exit), side by side with the pure simulation throughput of W spawned processes
    simulating the very same rollouts (the run's policies, seeds and sample indices, read back from
    its progress records) as M-sized batches in a loop, with nothing else: no bus, no leases, no
    updates. Reported as a ratio, and the wall time of the run taken apart: startup (launch to the
    first batch), batches (publication to the last result), updates (batch in to the next policy
    out: the PROPS update) and shutdown. Workers do the seed-only part of their next lease (draws,
    contexts) while the update runs, so a batch holds less than its rollouts' whole work and
    "inside batches" can exceed 100%; the end-to-end ratio is the figure that counts.
    The default run is long (1000 iterations, a bound threshold no run reaches) so that the ratio
    measures throughput, not the one-off start; the quick start's own run (about 90 iterations,
    ~4 s of which ~1 s is starting processes) is --iterations 200 --bound-threshold 4.5. The default
    W is the cores but one: the coordinator needs about 10 ms of CPU per iteration, which W = cores
    takes from the workers (measure it with --workers equal to the cores).
(b) Coordinator capacity. One coordinator (a subprocess) with a batch of M = 100000; submitter
    threads in several processes first lease the whole batch (leases of up to 1024 samples), compute
    the true gains of every sample, then all submit at once: accepted samples per second between
    the first submission and the last acknowledgement. Meanwhile a probe in its own process measures
    the lease round trip (the coordinator answers "batch fully leased"); the same probe measures it
    on the idle coordinator first. The coordinator checks every submitted gain against its seed, so
    this is the rate of fully verified results.

The machine is stated with every figure; on a shared machine the load average matters.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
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


def pct(xs, q):
    return float(np.percentile(np.asarray(xs) * 1e3, q)) if len(xs) else float("nan")


# ---- (a) efficiency --------------------------------------------------------------------------------------
def run_coordinator(args, run_dir: Path) -> dict:
    """props-coord start, timed from launch; each progress line stamped when it arrives."""
    port = free_port()
    cmd = [sys.executable, "-m", "coordinator.cli", "start", "--task", args.task, "-M", str(args.M), "--max-iterations",
           str(args.iterations), "--seed", str(args.seed), "--local-workers", str(args.workers), "--listen",
           f"tcp/127.0.0.1:{port}", "--run-dir", str(run_dir), "--run-id", "rt-" + uuid.uuid4().hex[:6], "--no-display"]
    cmd += ["--bound-threshold", str(args.bound_threshold)]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    arrivals = []
    for line in proc.stdout:
        if line.startswith("{"):
            arrivals.append(time.monotonic() - t0)
    _, status, ru = os.wait4(proc.pid, 0)
    wall = time.monotonic() - t0
    err = proc.stderr.read()
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        raise RuntimeError(f"props-coord start exited {code}: {err[-3000:]}")
    progress = [json.loads(x) for x in (run_dir / "progress.jsonl").read_text().splitlines()]
    return {"wall": wall, "arrivals": arrivals, "progress": progress, "coordinator_cpu_s": ru.ru_utime + ru.ru_stime}


def simulate_process(task_name: str, policies, seed: int, M: int, chunk: int, repeats: int, ready, go, out) -> None:
    """One pure simulation process: the run's batches, `chunk` rollouts per simulate call."""
    from props.sampling import SamplingPlan, context_seeds, draw_gains
    from rollout_worker.tasks import default_task

    task = default_task(task_name)
    jobs = []
    for it, mu, factor in policies:
        plan = SamplingPlan(np.asarray(mu), np.asarray(factor))
        jobs.append((plan, it))
    # Warm up (imports, numba's compiled kernels, fcl) outside the timing, as a worker's first lease does.
    plan, it = jobs[0]
    task.simulate(draw_gains(plan, seed, it, np.arange(2)), context_seeds(seed, it, np.arange(2)))
    ready.put(os.getpid())
    go.wait()
    t = time.perf_counter()
    cpu = time.process_time()
    n = 0
    for _ in range(repeats):
        for plan, it in jobs:
            for s in range(0, M, chunk):
                idx = np.arange(s, min(M, s + chunk))
                # What a worker does for a lease: draw the gains and contexts, simulate as one batch.
                task.simulate(draw_gains(plan, seed, it, idx), context_seeds(seed, it, idx))
                n += idx.size
    out.put((n, time.perf_counter() - t, time.process_time() - cpu))


def pure_throughput(policies, seed: int, M: int, W: int, chunk: int, repeats: int) -> dict:
    ctx = mp.get_context("spawn")
    ready, out, go = ctx.Queue(), ctx.Queue(), ctx.Event()
    procs = [ctx.Process(target=simulate_process, args=(TASK, policies, seed, M, chunk, repeats, ready, go, out)) for _ in range(W)]
    for p in procs:
        p.start()
    for _ in procs:
        ready.get(timeout=300)
    t = time.perf_counter()
    go.set()
    results = [out.get(timeout=900) for _ in procs]
    wall = time.perf_counter() - t
    for p in procs:
        p.join(30)
    n = sum(r[0] for r in results)
    return {"rollouts": n, "wall_s": wall, "rollouts_per_s": n / wall, "per_process_busy_s": [r[1] for r in results],
            "per_process_cpu_s": [r[2] for r in results]}


def part_a(args) -> dict:
    print(f"\n(a) efficiency: {args.task}, M = {args.M}, at most {args.iterations} iterations, W = {args.workers} local workers")
    tmp = Path(tempfile.mkdtemp(prefix="props-rt-"))
    # A short run first only to learn the run's policies; then pure / end to end / pure, so that a
    # shared machine's changing load shows as the spread of the two pure figures.
    run = run_coordinator(args, tmp / "run")
    prog = run["progress"]
    policies = [(r["iteration"], r["policy"]["mu"], r["policy"]["factor"]) for r in prog]
    before = pure_throughput(policies, args.seed, args.M, args.workers, args.M, args.repeats)
    run = run_coordinator(args, tmp / "run2")
    prog = run["progress"]
    K, M = len(prog), args.M
    batch = [r["batch_wall_s"] for r in prog]
    elapsed = [r["elapsed_s"] for r in prog]
    # elapsed_s is counted from the coordinator's t0 (just before the first policy goes out); the
    # progress line of iteration i arrives at arrivals[i] after launch: startup = launch -> t0.
    startup = run["arrivals"][0] - elapsed[0]
    updates = [elapsed[i] - elapsed[i - 1] - batch[i] for i in range(1, K)]
    shutdown = run["wall"] - run["arrivals"][-1]
    leases_per_batch = np.diff([0] + [r["leases"]["issued"] - r["leases"]["backup"] for r in prog])
    backups_per_batch = np.diff([0] + [r["leases"]["backup"] for r in prog])
    mean_lease = M / float(np.mean(leases_per_batch))
    assert policies == [(r["iteration"], r["policy"]["mu"], r["policy"]["factor"]) for r in prog]  # same seed, same run

    e2e = K * M / run["wall"]
    in_run = K * M / (elapsed[-1] + 0.0)
    in_batches = K * M / sum(batch)
    print(f"  props-coord start: {K} iterations, {run['wall']:.2f} s wall for {K * M} rollouts = {e2e:.0f} rollouts/s end to end; "
          f"{in_run:.0f}/s from the first policy to the last report; {in_batches:.0f}/s inside batches")
    after = pure_throughput(policies, args.seed, M, args.workers, M, args.repeats)
    pure = {"rollouts_per_s": 0.5 * (before["rollouts_per_s"] + after["rollouts_per_s"]),
            "cpu_s_per_rollout": 0.5 * (sum(before["per_process_cpu_s"]) / before["rollouts"] + sum(after["per_process_cpu_s"]) / after["rollouts"])}
    print(f"  pure simulation, {args.workers} processes, M-sized batches of the same rollouts: {before['rollouts_per_s']:.0f} rollouts/s "
          f"before the run, {after['rollouts_per_s']:.0f} after, mean {pure['rollouts_per_s']:.0f} ({after['rollouts']} rollouts each time)")
    chunk = max(1, int(round(mean_lease)))
    pure_lease = pure_throughput(policies, args.seed, M, args.workers, chunk, args.repeats)
    print(f"  pure simulation in lease-sized batches ({chunk} rollouts, the run's mean lease): {pure_lease['rollouts_per_s']:.0f} rollouts/s")
    ratio = e2e / pure["rollouts_per_s"]
    ideal_batches = K * M / pure["rollouts_per_s"]
    ideal_lease = K * M / pure_lease["rollouts_per_s"]
    breakdown = {
        "startup_s": startup,
        "batches_s": sum(batch),
        "of_which_simulation_at_pure_M_rate_s": ideal_batches,
        "of_which_smaller_batches_s": ideal_lease - ideal_batches,
        "of_which_bus_leases_tail_s": sum(batch) - ideal_lease,
        "updates_s": sum(updates),
        "shutdown_s": shutdown,
        "first_batch_s": batch[0],
    }
    steady = (K - 1) * M / sum(batch[1:]) if K > 1 else float("nan")
    cycle = (K - 1) * M / (elapsed[-1] - elapsed[0]) if K > 1 else float("nan")
    print(f"  efficiency: {100 * ratio:.1f}% end to end (goal >= 90%); {100 * in_run / pure['rollouts_per_s']:.1f}% without process "
          f"startup and shutdown; {100 * cycle / pure['rollouts_per_s']:.1f}% from the second batch on (batches and updates); "
          f"{100 * in_batches / pure['rollouts_per_s']:.1f}% inside batches, {100 * steady / pure['rollouts_per_s']:.1f}% inside batches "
          f"from the second on (workers prepare during updates: this can exceed 100%)")
    print(f"  where the {run['wall']:.2f} s went: startup {startup:.2f} s (interpreters, imports, router, worker spawn), "
          f"batches {sum(batch):.2f} s [simulation at the pure rate {ideal_batches:.2f} s, smaller batches "
          f"{breakdown['of_which_smaller_batches_s']:.2f} s, leases/submissions/tail {breakdown['of_which_bus_leases_tail_s']:.2f} s; "
          f"first batch {batch[0]:.2f} s incl. JIT loading], updates {sum(updates):.2f} s ({1e3 * np.mean(updates):.1f} ms each: "
          f"the PROPS update, while workers prepare; the report and checkpoint run during the next batch), shutdown {shutdown:.2f} s")
    cpu_eff = pure["cpu_s_per_rollout"] * K * M / run["coordinator_cpu_s"]
    print(f"  leases per batch {np.mean(leases_per_batch):.1f} (mean {mean_lease:.0f} rollouts each) + {np.mean(backups_per_batch):.1f} backups; "
          f"CPU of the run {run['coordinator_cpu_s']:.2f} s (coordinator and its local workers) against {pure['cpu_s_per_rollout'] * K * M:.2f} s "
          f"for the same rollouts simulated alone: CPU efficiency {100 * cpu_eff:.1f}% (less sensitive to the machine's other load)")
    return {"W": args.workers, "M": M, "iterations": K, "wall_s": run["wall"], "rollouts_per_s_end_to_end": e2e,
            "rollouts_per_s_first_policy_to_last_report": in_run, "rollouts_per_s_in_batches": in_batches,
            "pure_rollouts_per_s": pure["rollouts_per_s"], "pure_before_after": [before["rollouts_per_s"], after["rollouts_per_s"]],
            "cpu_efficiency": cpu_eff, "pure_lease_sized_rollouts_per_s": pure_lease["rollouts_per_s"],
            "lease_size": chunk, "efficiency": ratio, "efficiency_without_startup_shutdown": in_run / pure["rollouts_per_s"],
            "efficiency_in_batches": in_batches / pure["rollouts_per_s"], "efficiency_steady_cycle": cycle / pure["rollouts_per_s"],
            "efficiency_in_batches_after_first": steady / pure["rollouts_per_s"], "breakdown_s": breakdown,
            "update_ms_each": [1e3 * u for u in updates], "batch_wall_s": batch}


# ---- (b) coordinator capacity ----------------------------------------------------------------------------
def submitter_process(endpoint: str, run_id: str, name: str, threads: int, ready, go, out) -> None:
    import zenoh  # noqa: F401

    from props.sampling import SamplingPlan, draw_gains
    from protocol import Ack, Lease, LeaseRequest, Policy, RunKeys, Submit, Wait, bus, decode

    keys = RunKeys(run_id)
    sessions = [bus.open_session(bus.make_config("client", connect=[endpoint])) for _ in range(threads)]
    # Work goes only to ids on the bus: each thread's id declares its liveliness token.
    tokens = [bus.token(s, keys.alive_worker(f"{name}-{t}")) for t, s in enumerate(sessions)]  # noqa: F841
    policy = None
    while policy is None:
        got = bus.request(sessions[0], keys.policy, b"", 5.0)
        if got and got[0]:
            policy = decode(got[1], Policy)
        else:
            time.sleep(0.1)
    plan = SamplingPlan(policy.mu, policy.factor, policy.antithetic)
    # Lease as much of the batch as we can get (rate claimed high: leases of max_size).
    payloads = [[] for _ in range(threads)]
    k, last_start = 0, -1
    while True:
        got = bus.request(sessions[k % threads], keys.lease,
                          LeaseRequest(run=run_id, it=policy.it, worker=f"{name}-{k % threads}", rate=1e7).encode(), 5.0)
        msg = decode(got[1], Lease, Wait)
        # New leases come in increasing index order; once the batch is fully leased the coordinator
        # hands out backup copies of the oldest ones (lower indices): not needed here, stop.
        if isinstance(msg, Wait) or msg.start < last_start:
            break
        last_start = msg.start
        idx = np.arange(msg.start, msg.stop)
        xi = draw_gains(plan, policy.seed, policy.it, idx)  # the true gains: every result is accepted
        payloads[k % threads].append(Submit(run=run_id, it=policy.it, lease=msg.lease, worker=f"{name}-{k % threads}", start=msg.start,
                                            stop=msg.stop, xi=xi, costs=np.full(idx.size, 0.5), collided=np.zeros(idx.size, bool),
                                            sim_s=0.0, key=msg.key).encode())
        k += 1
    ready.put((name, sum(len(p) for p in payloads)))
    go.wait()
    acks, rtts, stamps = [], [], []

    def submit(i):
        for raw in payloads[i]:
            t = time.perf_counter()
            got = bus.request(sessions[i], keys.submit, raw, 30.0)
            dt = time.perf_counter() - t
            rtts.append(dt)
            stamps.append((time.time() - dt, time.time()))
            acks.append(decode(got[1], Ack) if got and got[0] else None)

    ts = [threading.Thread(target=submit, args=(i,)) for i in range(threads)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    for s in sessions:
        s.close()
    out.put({"accepted": sum(a.accepted for a in acks if a), "duplicates": sum(a.duplicates for a in acks if a),
             "failed": sum(a is None for a in acks), "rtts": rtts, "first": min(s for s, _ in stamps) if stamps else None,
             "last": max(e for _, e in stamps) if stamps else None, "submits": len(acks)})


def lease_probe(endpoint: str, run_id: str, seconds: float) -> list[float]:
    from protocol import LeaseRequest, RunKeys, bus

    keys = RunKeys(run_id)
    out = []
    with bus.open_session(bus.make_config("client", connect=[endpoint])) as s:
        token = bus.token(s, keys.alive_worker("probe"))  # noqa: F841
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            t = time.perf_counter()
            got = bus.request(s, keys.lease, LeaseRequest(run=run_id, it=0, worker="probe", rate=0.0).encode(), 5.0)
            if got is not None:
                out.append(time.perf_counter() - t)
            time.sleep(0.005)
    return out


def probe_process(endpoint, run_id, seconds, go, out):
    go.wait()
    out.put(lease_probe(endpoint, run_id, seconds))


def part_b(args) -> dict:
    M = 100_000
    print(f"\n(b) coordinator capacity: one batch of M = {M}, {args.submitters} submitter processes x {args.threads} threads")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run_id = "cap-" + uuid.uuid4().hex[:6]
    tmp = Path(tempfile.mkdtemp(prefix="props-cap-"))
    (tmp / "run.toml").write_text("\n".join([
        'task = "quadratic"', 'algorithm = "props"', f"M = {M}", "L = 1", "seed = 1", "max_iterations = 1",
        "bound_threshold = 1e-9", f'run_id = "{run_id}"', f'listen = ["{endpoint}"]', "local_workers = 0",
        "audit_fraction = 0.0",  # the serving path's capacity: no re-simulation, no probation budget
        "[lease]", "min_deadline_s = 600.0", "max_size = 1024",
    ]) + "\n")
    coord = subprocess.Popen([sys.executable, "-m", "coordinator.cli", "start", "--config", str(tmp / "run.toml"), "--run-dir",
                              str(tmp / "run"), "--no-display"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ctx = mp.get_context("spawn")
    ready, out, go = ctx.Queue(), ctx.Queue(), ctx.Event()
    subs = [ctx.Process(target=submitter_process, args=(endpoint, run_id, f"s{p}", args.threads, ready, go, out))
            for p in range(args.submitters)]
    for p in subs:
        p.start()
    leased = [ready.get(timeout=600) for _ in subs]
    idle = lease_probe(endpoint, run_id, 1.0)
    pout = ctx.Queue()
    probe = ctx.Process(target=probe_process, args=(endpoint, run_id, 3.0, go, pout))
    probe.start()
    time.sleep(0.5)
    go.set()
    results = [out.get(timeout=600) for _ in subs]
    under_load = pout.get(timeout=60)
    for p in subs + [probe]:
        p.join(30)
    coord.communicate(timeout=120)
    accepted = sum(r["accepted"] for r in results)
    first = min(r["first"] for r in results if r["first"])
    last = max(r["last"] for r in results if r["last"])
    rtts = [x for r in results for x in r["rtts"]]
    rate = accepted / (last - first)
    print(f"  {sum(n for _, n in leased)} leases pre-computed; {accepted} samples accepted ({sum(r['duplicates'] for r in results)} duplicates, "
          f"{sum(r['failed'] for r in results)} unanswered) in {last - first:.2f} s: {rate:.0f} verified samples/s (goal >= 20000)")
    print(f"  submit round trip (1024-sample leases, {len(rtts)} of them): p50 {pct(rtts, 50):.1f} ms, p99 {pct(rtts, 99):.1f} ms")
    print(f"  lease round trip, idle coordinator: n = {len(idle)}, p50 {pct(idle, 50):.2f} ms, p99 {pct(idle, 99):.2f} ms; "
          f"under the submission storm: n = {len(under_load)}, p50 {pct(under_load, 50):.2f} ms, p99 {pct(under_load, 99):.2f} ms")
    return {"M": M, "submitters": args.submitters, "threads": args.threads, "accepted": accepted, "seconds": last - first,
            "samples_per_s": rate, "submit_rtt_ms": {"p50": pct(rtts, 50), "p99": pct(rtts, 99)},
            "lease_rtt_idle_ms": {"n": len(idle), "p50": pct(idle, 50), "p99": pct(idle, 99)},
            "lease_rtt_under_load_ms": {"n": len(under_load), "p50": pct(under_load, 50), "p99": pct(under_load, 99)}}


TASK = "car"  # (a)'s scenario, set from --task (read by the pure simulation processes' launcher)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", choices=["a", "b", "both"], default="both")
    ap.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 1) - 1),
                    help="W: local workers and pure simulation processes (default: the cores but one, for the coordinator)")
    ap.add_argument("-M", type=int, default=300)
    ap.add_argument("--task", choices=["car", "quadrotor"], default="car", help="(a) the scenario run end to end")
    ap.add_argument("--iterations", type=int, default=1000, help="(a) --max-iterations of the run")
    ap.add_argument("--bound-threshold", type=float, default=1e-9,
                    help="(a) the run's --bound-threshold (default 1e-9: never reached, the run is --iterations long; "
                         "4.5, the car's default, times the quick start's run)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=1, help="passes of the pure simulation over the run's batches")
    ap.add_argument("--submitters", type=int, default=4, help="(b) submitter processes")
    ap.add_argument("--threads", type=int, default=4, help="(b) submitting threads (sessions) per process")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    global TASK
    TASK = args.task
    print(f"machine: {machine()}")
    fig = {"machine": machine()}
    if args.part in ("a", "both"):
        fig["efficiency"] = part_a(args)
    if args.part in ("b", "both"):
        fig["capacity"] = part_b(args)
    print(f"machine at the end: load average {os.getloadavg()[0]:.2f}")
    if args.json:
        args.json.write_text(json.dumps(fig, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
