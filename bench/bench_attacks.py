"""Benchmark (issue 22, "an open bus"): the attacks of a client that takes as many ids as it likes,
each against the undisturbed run on the same machine. Run by hand:

    python bench/bench_attacks.py [--parts certificate floods overhead] [--small]

(certificate) Three runs of the car with the issue's settings (M = 300, seed 7, 30 iterations,
    K = 3000 per target; the truth of each certified target estimated here by Monte Carlo): honest;
    with a sybil liar during certification (a new id per lease, one hidden collision per lease, at most 6 lying ids alive, dropping those the public
    worker_quarantined events name); with a sybil liar during training (one uncaught id at a time, its
    50 costliest samples per lease reported as cost 0). Per run: the final policy equal to the
    honest run's or not, the in-run bound of the last iteration, each target's certified cost and
    collision bounds beside the truth, lies submitted / acknowledged / left in the certificate's
    samples (re-simulated here) / bounded by the certificate's own lie bound.
(floods) One run (quadratic, M = 64, a fixed cost per simulate call, one honest local worker) and, one
    after the other, a hoarder taking a new id per lease request, a 20,000-request lease flood from
    made-up ids (64 outstanding, one id in a hundred with a token) and a token churn: the median
    batch wall time of the batches within each attack against the batches just before it, in the
    same run, and the bytes per second of events.jsonl and of the events key during each.
(overhead) `props-coord start` of the car with W local workers at each M, defences off
    (audit_fraction 0: no audits and no probation) and on (the defaults: audits of 2% and probation
    of new ids), interleaved: rollouts/s (M x iterations / the run's elapsed_s). Liveliness-gated
    leases and aggregated events cannot be switched off: both columns have them.

--small is a quick pass (about 2 minutes on 2 cores): M = 100 and 8 iterations for the certificate,
whose certification then lasts about a second, too short for the liar to take much of it.

Every attacker is a process of its own (tests/attackers.py), as a real one is; the coordinator runs in
this process, the honest workers in theirs. On a shared machine the load average matters: it is
printed with the machine, and again before each part.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from common import free_port, machine  # noqa: E402

ATTACKERS = ROOT / "tests" / "attackers.py"


def load() -> str:
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


class Run:
    """coordinator.app.start in a thread of this process; its progress records as they come."""

    def __init__(self, config) -> None:
        from coordinator import app

        self.records: list[dict] = []
        self.result: dict | None = None
        self.error: BaseException | None = None
        self.stop = threading.Event()

        def target() -> None:
            try:
                self.result = app.start(config, on_progress=self.records.append, stop=self.stop)
            except BaseException as e:  # raised again by join
                self.error = e

        self.thread = threading.Thread(target=target, daemon=True)
        self.thread.start()

    def wait_records(self, count: int, timeout: float = 300) -> None:
        deadline = time.monotonic() + timeout
        while len(self.records) < count and time.monotonic() < deadline and self.thread.is_alive():
            time.sleep(0.05)
        if len(self.records) < count:
            raise RuntimeError(f"{len(self.records)} iterations, not {count} ({self.error!r})")

    def join(self, timeout: float = 600) -> dict:
        self.thread.join(timeout)
        if self.thread.is_alive():
            self.stop.set()
            self.thread.join(15)
            raise TimeoutError(f"the run did not finish within {timeout} s")
        if self.error is not None:
            raise self.error
        return self.result


class Attacker:
    """python tests/attackers.py MODE ENDPOINT RUN ARGS...; begun() waits for its first line (it is on
    the bus and has begun); finish() closes its stdin and returns its last JSON line (its report)."""

    def __init__(self, mode: str, endpoint: str, run: str, *args) -> None:
        self.proc = subprocess.Popen([sys.executable, str(ATTACKERS), mode, endpoint, run, *map(str, args)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def begun(self) -> "Attacker":
        self.first = self.line()
        return self

    def line(self) -> dict:
        return json.loads(self.proc.stdout.readline())

    def finish(self, timeout: float = 60) -> dict:
        out, _ = self.proc.communicate("", timeout=timeout)
        lines = [x for x in out.strip().splitlines() if x.strip()]
        return json.loads(lines[-1]) if lines else {}


# ---- certificate honest vs attacked -----------------------------------------------------------------


def truth_of(task, final: dict, target: str, n: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """((E[cost], its standard error), (P(collision), its standard error)) of a certified target, by
    Monte Carlo on seeds no run draws."""
    from props.sampling import SamplingPlan, context_seeds, draw_gains

    idx = np.arange(n)
    mu = np.asarray(final["mu"], float)
    if target == "policy":
        xi = draw_gains(SamplingPlan(mu, np.asarray(final["factor"], float)), 987_654_321, 0, idx)
    else:
        xi = np.repeat(mu[None], n, 0)
    r = task.simulate(xi, context_seeds(987_654_321, 1, idx))
    se = np.sqrt(n)
    return ((float(r.costs.mean()), float(r.costs.std() / se)), (float(r.collided.mean()), float(r.collided.std() / se)))


def certificate_part(args) -> None:
    from coordinator.config import RunConfig
    from coordinator.leases import LeasePolicy
    from rollout_worker.tasks import make_task

    print(f"\n## certificate honest vs attacked ({load()})\n")
    print(f"car, M = {args.cert_M}, {args.cert_iterations} iterations, seed 7, K = {args.cert_K} per target, W = "
          f"{args.workers} honest local workers, leases of 4 to 64; truth: {args.truth_rollouts} rollouts of each "
          f"target on fresh seeds (its standard error beside it)\n")
    rows = []
    honest_final = None
    for attack in ("none", "certify", "train"):
        tmp = Path(tempfile.mkdtemp(prefix="bench-attacks-"))
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        cfg = RunConfig(task="car", M=args.cert_M, L=3, seed=7, max_iterations=args.cert_iterations, bound_threshold=1e-9,
                        certify_samples=args.cert_K, run_id=f"ba-{attack}-" + os.urandom(3).hex(), run_dir=str(tmp / "run"),
                        listen=(endpoint,), local_workers=args.workers,
                        lease=LeasePolicy(first_size=4, max_size=64, min_deadline_s=5.0), link_lease_ms=1000)
        t0 = time.monotonic()
        # The liar first: its interpreter starts while the run does, and its session waits for the router.
        liar = Attacker("liar", endpoint, cfg.run_id, attack) if attack != "none" else None
        run = Run(cfg)
        try:
            if liar is not None:
                liar.begun()
            run.join()
        finally:
            report = liar.finish() if liar is not None else {}
        wall = time.monotonic() - t0
        run_dir = tmp / "run"
        final = json.loads((run_dir / "final_policy.json").read_text())
        cert = json.loads((run_dir / "certificate.json").read_text())
        task = make_task(cert["task"])
        with np.load(run_dir / "certificate_batch.npz", allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        honest_final = honest_final or final
        same = final["mu"] == honest_final["mu"] and final["factor"] == honest_final["factor"]
        for t in cert["targets"]:
            name = t["target"]
            resim = task.simulate(arrays[f"{name}_gains"], arrays[f"{name}_seeds"])
            left = int(np.count_nonzero((resim.costs != arrays[f"{name}_costs"]) | (resim.collided != arrays[f"{name}_collided"])))
            truth = truth_of(task, final, name, args.truth_rollouts)
            a = t.get("audit", {})
            rows.append(dict(liar=attack, target=name, same=same, inrun=run.records[-1]["bound"]["cost"], cost=t["cost_bound"],
                             truth=truth, coll=t["collision_bound"], collisions=t["collisions"], left=left,
                             lie_bound=a.get("lies_bound"), detected=a.get("detected"), wall=wall, **report))
    print("| liar | target | final policy = honest's | in-run bound (last) | cost bound | truth cost (se) | collision bound "
          "| truth P(collision) (se) | collisions in its K | lies submitted | lies acked | lies left in its samples "
          "| its lie bound | lies its coins caught | liar ids | ids caught | run wall s |")
    print("|" + "---|" * 17)
    for r in rows:
        (c, cse), (p, pse) = r["truth"]
        print(f"| {r['liar']} | {r['target']} | {r['same']} | {r['inrun']:.4f} | {r['cost']:.4f} | {c:.4f} ({cse:.4f}) "
              f"| {r['coll']:.4f} | {p:.4f} ({pse:.4f}) | {r['collisions']} | {r.get('lies_submitted', 0)} "
              f"| {r.get('lies_acked', 0)} | {r['left']} | {r['lie_bound']} | {r['detected']} | {r.get('ids', 0)} "
              f"| {r.get('caught', 0)} | {r['wall']:.0f} |", flush=True)
    for r in rows[::2]:
        if r.get("not_leased"):
            print(f"\n{r['liar']} liar: {r.get('leases', 0)} leases; not leased or not accepted: {r['not_leased']}")
    held = all(r["cost"] >= r["truth"][0][0] and r["coll"] >= r["truth"][1][0] for r in rows)
    print(f"\nevery certified bound at or above its Monte Carlo truth: {held}")


# ---- floods: the honest rate in the same run -------------------------------------------------------


def floods_part(args) -> None:
    from coordinator.config import RunConfig
    from coordinator.leases import LeasePolicy
    from protocol import RunKeys, bus

    print(f"\n## floods: the honest iteration rate in the same run ({load()})\n")
    tmp = Path(tempfile.mkdtemp(prefix="bench-attacks-"))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = RunConfig(task="quadratic", M=64, L=2, max_iterations=1_000_000, bound_threshold=1e-9, certify_samples=0,
                    run_id="bf-" + os.urandom(3).hex(), run_dir=str(tmp / "run"), listen=(endpoint,), local_workers=1,
                    lease=LeasePolicy(first_size=4, max_size=64), link_lease_ms=1000, task_params={"work": args.work})
    print(f"quadratic, work {args.work} per simulate call, M = 64, one honest local worker; {args.batches} batches "
          f"before each attack; the hoarder and the churn for {args.attack_s:g} s and at least as many batches\n")
    run = Run(cfg)
    events_file = tmp / "run" / "events.jsonl"
    bus_bytes = [0]
    session = bus.open_session(bus.make_config("client", connect=[endpoint]))
    sub = bus.subscribe(session, RunKeys(cfg.run_id).events, lambda _k, payload: bus_bytes.__setitem__(0, bus_bytes[0] + len(payload)))
    rows = []

    def window(start: int, stop: int) -> list[float]:
        return [r["batch_wall_s"] for r in run.records[start:stop]]

    def measure(attack: str, begin, end) -> None:
        """begin() starts the attack and returns the attacker; end(attacker) waits for the attack's
        end and returns the attacker's report."""
        run.wait_records(len(run.records) + args.batches)
        before = window(len(run.records) - args.batches, len(run.records))
        attacker = begin()
        first, t0, f0, b0 = len(run.records) + 1, time.monotonic(), events_file.stat().st_size, bus_bytes[0]
        report = end(attacker)
        last, seconds = len(run.records), time.monotonic() - t0
        grown, on_bus = events_file.stat().st_size - f0, bus_bytes[0] - b0
        report = attacker.finish() or report
        within = window(first, last)
        hb = statistics.median(before)
        ab = statistics.median(within) if within else float("inf")
        rows.append((attack, hb, ab, len(within), hb / ab, grown / seconds, on_bus / seconds, seconds, report))

    def for_a_while(a):
        """At least args.attack_s seconds and args.batches batches (bytes per second need the time)."""
        run.wait_records(len(run.records) + args.batches + 1)
        end = time.monotonic() + args.attack_s
        while time.monotonic() < end and run.thread.is_alive():
            time.sleep(0.05)
        return {}

    def flood_end(a):
        return a.line()  # every request answered: the flood is over

    try:
        run.wait_records(3)  # probation and compiles behind
        t0, f0, b0, n0 = time.monotonic(), events_file.stat().st_size, bus_bytes[0], len(run.records)
        run.wait_records(n0 + args.batches)
        quiet = ((events_file.stat().st_size - f0) / (time.monotonic() - t0), (bus_bytes[0] - b0) / (time.monotonic() - t0))
        measure("hoarder (new id per lease)", lambda: Attacker("hoard", endpoint, cfg.run_id).begun(), for_a_while)
        measure(f"lease flood ({args.requests} requests)",
                lambda: Attacker("flood", endpoint, cfg.run_id, args.requests, args.requests // 100, 64).begun(),
                flood_end)
        measure("token churn", lambda: Attacker("churn", endpoint, cfg.run_id).begun(), for_a_while)
    finally:
        run.stop.set()
        run.thread.join(30)
        bus.undeclare([sub])
        session.close()
    print("| attack | honest batch s (median, just before) | batch s within the attack | batches within | rate ratio "
          "(attacked / honest) | events.jsonl B/s | events key B/s | attack s | attacker's report |")
    print("|" + "---|" * 9)
    print(f"| none | | | | | {quiet[0]:.0f} | {quiet[1]:.0f} | | |")
    for r in rows:
        rep = {k: v for k, v in r[8].items() if k != "iterations"}
        print(f"| {r[0]} | {r[1]:.3f} | {r[2]:.3f} | {r[3]} | {r[4]:.2f} | {r[5]:.0f} | {r[6]:.0f} | {r[7]:.1f} | {rep} |",
              flush=True)


# ---- the defences' overhead on an honest run -------------------------------------------------------


def overhead_run(M: int, iterations: int, workers: int, fraction: float) -> float:
    tmp = Path(tempfile.mkdtemp(prefix="bench-attacks-"))
    config = tmp / "run.toml"
    config.write_text(f'task = "car"\nM = {M}\nmax_iterations = {iterations}\nbound_threshold = 1e-9\ncertify_samples = 0\n'
                      f'audit_fraction = {fraction}\nlocal_workers = {workers}\nrun_dir = "{tmp / "run"}"\n'
                      f'listen = ["tcp/127.0.0.1:{free_port()}"]\n')
    out = subprocess.run([sys.executable, "-m", "coordinator.cli", "start", "--config", str(config), "--no-display"],
                         check=True, capture_output=True, text=True, cwd=ROOT).stdout
    last = json.loads(out.splitlines()[-1])
    return last["M"] * (last["iteration"] + 1) / last["elapsed_s"]


def overhead_part(args) -> None:
    print(f"\n## the defences' overhead on an honest run ({load()})\n")
    print(f"car, W = {args.workers} local workers, {args.repeats} repeat(s) interleaved, certify_samples 0\n")
    print("| M | iterations | rollouts/s, defences off (audit 0, no probation) | rollouts/s, on (audit 2%, probation) "
          "| ratio on / off (median of repeats) | load after |")
    print("|---|---|---|---|---|---|")
    for M in args.overhead_M:
        iterations = max(8, args.overhead_rollouts // M)  # probation audits the first batches more: not all of a short run
        off, on = [], []
        for _ in range(args.repeats):
            off.append(overhead_run(M, iterations, args.workers, 0.0))
            on.append(overhead_run(M, iterations, args.workers, 0.02))
        ratio = statistics.median(a / b for a, b in zip(on, off))
        print(f"| {M} | {iterations} | {', '.join(f'{x:.0f}' for x in off)} | {', '.join(f'{x:.0f}' for x in on)} | "
              f"{ratio:.3f} | {os.getloadavg()[0]:.2f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", nargs="+", choices=("certificate", "floods", "overhead"),
                    default=["certificate", "floods", "overhead"])
    ap.add_argument("--small", action="store_true", help="a quick pass: smaller runs everywhere (the figures are noisier)")
    ap.add_argument("--workers", type=int, default=2, help="honest local workers (W) of the certificate and overhead runs")
    ap.add_argument("--cert-M", type=int, default=300)
    ap.add_argument("--cert-iterations", type=int, default=30)
    ap.add_argument("--cert-K", type=int, default=3000, help="certification samples per target")
    ap.add_argument("--truth-rollouts", type=int, default=100_000, help="Monte Carlo rollouts of each certified target")
    ap.add_argument("--work", type=int, default=3000, help="the flood run's quadratic busy loop per simulate call")
    ap.add_argument("--batches", type=int, default=8, help="batches measured before each flood and within hoard and churn")
    ap.add_argument("--requests", type=int, default=20_000, help="lease requests of the flood")
    ap.add_argument("--attack-s", type=float, default=20.0, help="seconds of the hoarder and of the churn (at least)")
    ap.add_argument("--overhead-M", type=int, nargs="+", default=[300, 3000])
    ap.add_argument("--overhead-rollouts", type=int, default=30_000, help="rollouts per overhead run (iterations = this / M)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    if args.small:
        args.cert_M, args.cert_iterations, args.cert_K, args.truth_rollouts = 100, 8, 3000, 20_000
        args.batches, args.attack_s, args.overhead_rollouts, args.repeats = 6, 8.0, 9000, 1
    print(machine())
    if "certificate" in args.parts:
        certificate_part(args)
    if "floods" in args.parts:
        floods_part(args)
    if "overhead" in args.parts:
        overhead_part(args)


if __name__ == "__main__":
    main()
