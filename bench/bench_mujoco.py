"""Benchmark of the MuJoCo example plugin (examples/mujoco_reach): rollout-steps per second per core,
batched with mujoco.rollout against one rollout at a time, and the end-to-end efficiency of a run on
it (bench_runtime's measure, part a). Run by hand:

    python bench/bench_mujoco.py [--batch 300] [--repeats 3] [--naive 20] [--threads 2]
                                 [--efficiency] [--workers W] [--iterations 40] [--json out.json]

Rows (rollout-steps = rollouts x n_steps, the nominal figure a worker delivers; a collided rollout
stops early, so the steps MuJoCo integrated are reported beside it):
  batched        task.simulate on the whole batch: one mujoco.rollout call per control period for
                 every live rollout, the controller vectorised in numpy between calls (a worker's work)
  one at a time  the same simulate called once per rollout (B = 1): the same C calls, one row each
  plain loop     one rollout at a time through MuJoCo's Python API, mj_step per physics step on one
                 MjData and the controller every period (what a gym-style loop does); its costs are
                 checked equal, bit for bit, to the batched ones
  physics only   the batch's full horizon in one open-loop mujoco.rollout call, no controller (a
                 ceiling: MuJoCo's own step rate on this model)
  threads        batched with mujoco.rollout's thread pool (--threads N): wall-clock steps/s of N
                 threads, not per core, and a worker process is one core, so this is for reference
Policies: the task's default (most rollouts collide early) and the one a run learns (few collide:
full-length rollouts, the slower case). Single-threaded numpy and BLAS (env set before import).

--efficiency: bench_runtime's part (a) on the task: `props-coord start --task mujoco-reach` end to
end (W local workers) against W spawned processes simulating the very same rollouts with nothing
else. The plugin must be importable by those processes: this script installs it into a temporary
folder (pip --no-deps --target, no network) and puts that on PYTHONPATH unless it is installed.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
from common import machine  # noqa: E402

# The policy a default run reaches (mu after ~100 iterations of PROPS, examples/mujoco_reach/README.md).
LEARNED = np.array([2.33, 0.79, 0.145, 0.077])


def ensure_plugin() -> str:
    """Make `mujoco-reach` findable here and in child processes; returns where it came from."""
    from rollout_worker import tasks

    if "mujoco-reach" in tasks.registry():
        return tasks.registry()["mujoco-reach"].provider + " (installed)"
    tmp = Path(tempfile.mkdtemp(prefix="props-mujoco-"))
    site, src = tmp / "site", tmp / "src"
    # From a copy: a build in the source folder would leave build/ and *.egg-info there.
    shutil.copytree(ROOT / "examples" / "mujoco_reach", src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation", "--no-index",
                    "--disable-pip-version-check", "--target", str(site), str(src)], check=True, timeout=300)
    sys.path.insert(0, str(site))
    os.environ["PYTHONPATH"] = os.pathsep.join([str(site)] + [p for p in [os.environ.get("PYTHONPATH")] if p])
    tasks.registry_changed()
    return f"props-mujoco-reach from {site} (pip --target)"


def timed(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def peak_traced_mib(fn) -> float:
    tracemalloc.start()
    fn()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 2**20


def policy_batch(task, b: int, mu=None, seed: int = 0):
    mu0, sigma = task.default_policy()
    if mu is None:
        mu = mu0
    else:
        sigma = 0.05 * np.abs(mu) + 0.01
    rng = np.random.default_rng(seed)
    return mu + sigma * rng.standard_normal((b, task.n)), rng.integers(0, 2**64 - 1, b, dtype=np.uint64, endpoint=True)


def plain_loop(task, gains, seeds) -> np.ndarray:
    """Costs of one rollout at a time on one MjData with mj_step: the task's model, controller and
    cost, without mujoco.rollout (its contract: the same numbers)."""
    import mujoco
    from props_mujoco_reach import model as mdl
    from props_mujoco_reach.task import Scenes, controller_gains, torques

    p, m = task.params, task.model
    d = mujoco.MjData(m)
    T, k = p.n_steps, p.control_steps
    costs = np.empty(len(seeds))
    g = controller_gains(gains)
    for i in range(len(seeds)):
        s = task.prepare(seeds[i:i + 1])
        mujoco.mj_resetData(m, d)
        d.qpos[:] = s.q0[0]
        for j in range(p.obstacles_max):
            d.mocap_pos[j] = (*s.obstacles[0, j], mdl.PLANE_Z) if s.present[0, j] else mdl.PARK + np.array([j, 0.0, 0.0])
        d.ctrl[2] = d.ctrl[3] = min(g[i, 1], mdl.DAMPER_MAX)
        total, hit, dist = 0.0, False, 0.0
        for period in range(T // k):
            d.ctrl[:2] = torques(d.qpos[None, :].copy(), Scenes(*s), g[i:i + 1], p)[0]
            for _ in range(k + 1 if period == T // k - 1 else k):
                mujoco.mj_step(m, d)
                dist = float(np.sqrt((d.sensordata[0] - s.target[0, 0]) ** 2 + (d.sensordata[1] - s.target[0, 1]) ** 2))
                total += dist
                hit = hit or d.sensordata[mdl.SENSOR_CONTACT] > 0
            if hit:
                break
        costs[i] = p.cost_bound if hit else min(p.cost_bound, total / (T + 1) + p.qf * dist)
    return costs


def integrated_steps(task, gains, seeds) -> int:
    """Physics steps MuJoCo took for the batch: rollouts leave at the end of the period they collide in."""
    res = task.simulate(gains, seeds, trajectories=True)
    k, T = task.params.control_steps, task.n_steps
    steps = 0
    for i in range(len(seeds)):
        if not res.collided[i]:
            steps += T + 1
            continue
        traj = res.trajectories[i]
        moving = np.flatnonzero(np.any(traj != traj[-1], axis=1))
        first = int(moving.max()) + 1 if moving.size else 0
        steps += min(T + 1, (first // k + 1) * k)
    return steps


def bench_steps(b: int, repeats: int, n_naive: int, threads: int) -> list[dict]:
    import mujoco
    from props_mujoco_reach import model as mdl

    from rollout_worker.tasks import default_task

    task = default_task("mujoco-reach")
    rows = []
    for label, mu in (("default policy", None), ("learned policy", LEARNED)):
        gains, seeds = policy_batch(task, b, mu)
        scenes = task.prepare(seeds)
        task.simulate(gains[:2], seeds[:2])
        t_batch = timed(lambda: task.simulate(gains, seeds, prepared=scenes), repeats)
        t_prepare = timed(lambda: task.prepare(seeds), repeats)
        res = task.simulate(gains, seeds)
        t_one = timed(lambda: [task.simulate(gains[i:i + 1], seeds[i:i + 1], prepared=task.prepare(seeds[i:i + 1]))
                               for i in range(b)], 1) - t_prepare
        n = min(n_naive, b)
        t0 = time.perf_counter()
        naive = plain_loop(task, gains[:n], seeds[:n])
        t_naive = (time.perf_counter() - t0) / n  # includes its own prepare, about 0.1 ms a rollout
        same = bool(np.array_equal(naive, res.costs[:n]))
        steps = integrated_steps(task, gains, seeds)
        nominal = b * task.n_steps
        row = {
            "policy": label, "B": b, "n_steps": task.n_steps, "collision_rate": float(res.collided.mean()),
            "mean_cost": float(res.costs.mean()),
            "batched_s": t_batch, "batched_steps_per_s": nominal / t_batch, "integrated_steps_per_s": steps / t_batch,
            "integrated_fraction": steps / nominal, "prepare_s": t_prepare,
            "one_at_a_time_steps_per_s": nominal / t_one,
            "plain_loop_steps_per_s": task.n_steps / t_naive, "plain_loop_rollouts": n, "plain_loop_same_costs": same,
            "peak_traced_MiB": peak_traced_mib(lambda: task.simulate(gains, seeds, prepared=scenes)),
            "declared_MiB": b * task.bytes_per_rollout / 2**20,
        }
        if threads > 1:
            tt = type(task)(task.params, nthread=threads)
            tt.simulate(gains[:2], seeds[:2])
            row["threads"] = threads
            row["threaded_wall_steps_per_s"] = nominal / timed(lambda: tt.simulate(gains, seeds, prepared=scenes), repeats)
            row["threaded_same_costs"] = bool(np.array_equal(tt.simulate(gains, seeds).costs, res.costs))
        rows.append(row)
    # MuJoCo alone: the whole horizon open loop, zero torques, the same model and scenes.
    gains, seeds = policy_batch(task, b, LEARNED)
    s = task.prepare(seeds)
    lay, T = task.layout, task.n_steps
    state0 = np.zeros((b, lay.nstate))
    state0[:, mdl.S_QPOS:mdl.S_QPOS + 2] = s.q0
    control = np.zeros((b, T, lay.ncontrol))
    control[:, :, 2:4] = 1.0
    control[:, :, mdl.NU:] = np.where(s.present[..., None], np.concatenate([s.obstacles, np.full(s.present.shape + (1,), mdl.PLANE_Z)], 2),
                                      mdl.PARK).reshape(b, 1, -1)
    from mujoco import rollout

    with rollout.Rollout(nthread=0) as r:
        def physics():
            r.rollout([task.model] * b, [mujoco.MjData(task.model)], state0, control, control_spec=mdl.CONTROL_SPEC)
        physics()
        t_phys = timed(physics, repeats)
    rows.append({"policy": "physics only (open loop)", "B": b, "n_steps": T, "batched_s": t_phys,
                 "batched_steps_per_s": b * T / t_phys})
    return rows


def efficiency(args) -> dict:
    import bench_runtime

    bench_runtime.TASK = "mujoco-reach"
    ns = argparse.Namespace(task="mujoco-reach", M=args.M, iterations=args.iterations, seed=args.seed, workers=args.workers,
                            bound_threshold=args.bound_threshold, repeats=1)
    return bench_runtime.part_a(ns)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--naive", type=int, default=20, help="rollouts in the plain mj_step loop")
    ap.add_argument("--threads", type=int, default=0, help="also time mujoco.rollout's thread pool with this many threads")
    ap.add_argument("--efficiency", action="store_true", help="also run bench_runtime's end-to-end efficiency on the task")
    ap.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 1) - 1), help="W for --efficiency")
    ap.add_argument("-M", type=int, default=300)
    ap.add_argument("--iterations", type=int, default=40, help="--max-iterations of the --efficiency run (~1 s each on one core)")
    ap.add_argument("--bound-threshold", type=float, default=1e-9, help="never reached by default: the run is --iterations long")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    import mujoco

    source = ensure_plugin()
    print(f"machine: {machine()}")
    print(f"mujoco {mujoco.__version__}; task: {source}; single-threaded unless stated")
    rows = bench_steps(args.batch, args.repeats, args.naive, args.threads)
    print(f"{'policy':26s} {'coll':>5s} {'batched':>12s} {'one-at-a-time':>14s} {'plain loop':>11s} {'ratio':>6s} {'batch':>8s} {'peak MiB':>9s}")
    for r in rows:
        if "one_at_a_time_steps_per_s" not in r:
            print(f"{r['policy']:26s} {'':5s} {r['batched_steps_per_s'] / 1e6:9.3f} M/s   (B = {r['B']}, {r['n_steps']} steps, "
                  f"{1e3 * r['batched_s']:.0f} ms: MuJoCo's step alone, the ceiling)")
            continue
        print(f"{r['policy']:26s} {r['collision_rate']:5.2f} {r['batched_steps_per_s'] / 1e6:9.3f} M/s {r['one_at_a_time_steps_per_s'] / 1e6:11.3f} M/s "
              f"{r['plain_loop_steps_per_s'] / 1e6:7.3f} M/s {r['batched_steps_per_s'] / r['one_at_a_time_steps_per_s']:5.1f}x "
              f"{1e3 * r['batched_s']:6.0f} ms {r['peak_traced_MiB']:6.2f} (declared {r['declared_MiB']:.2f})")
        extra = f"  [{r['threads']} threads: {r['threaded_wall_steps_per_s'] / 1e6:.3f} M/s wall, same costs: {r['threaded_same_costs']}]" if "threads" in r else ""
        print(f"{'':26s} integrated {r['integrated_steps_per_s'] / 1e6:.3f} M/s ({100 * r['integrated_fraction']:.0f}% of nominal steps); "
              f"plain loop: same costs as batched: {r['plain_loop_same_costs']} ({r['plain_loop_rollouts']} rollouts); "
              f"prepare {1e3 * r['prepare_s']:.0f} ms per batch{extra}")
    fig = {"machine": machine(), "mujoco": mujoco.__version__, "steps": rows}
    if args.efficiency:
        fig["efficiency"] = efficiency(args)
    print(f"process max RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB; "
          f"load average at the end {os.getloadavg()[0]:.2f}")
    if args.json:
        args.json.write_text(json.dumps(fig, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
