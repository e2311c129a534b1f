"""Figures of one run from its run directory: convergence (cost, collisions, both bounds) and the
trajectories of the first and the last policy (the paper's Figs. 2, 4 and 6 for a single run)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from . import checkpoint as ckpt


def _series(records: list[dict], get) -> np.ndarray:
    """Values per iteration; an undefined bound (null) becomes NaN, which matplotlib draws as a gap."""
    return np.array([np.nan if get(r) is None else get(r) for r in records], dtype=float)


def plot_convergence(run_dir: Path, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = ckpt.read_progress(run_dir)
    if not records:
        raise ValueError(f"{run_dir} has no progress yet")
    it = np.array([r["iteration"] for r in records])
    fig, (ax_cost, ax_coll) = plt.subplots(1, 2, figsize=(11, 4))
    ax_cost.plot(it, _series(records, lambda r: r["cost"]["mean"]), label="empirical cost (batch mean)")
    ax_cost.plot(it, _series(records, lambda r: r["bound"]["cost"]), label=f"PAC bound on cost ({1 - records[0]['delta']:.0%})")
    ax_cost.plot(it, _series(records, lambda r: r.get("predicted_bound")), "--", label="bound predicted before the batch")
    ax_cost.set(xlabel="iteration", ylabel="cost", title="Cost")
    ax_coll.plot(it, _series(records, lambda r: r["collision_rate"]), label="collision rate (batch)")
    ax_coll.plot(it, _series(records, lambda r: r["bound"]["collision"]), label="PAC bound on P(collision)")
    ax_coll.set(xlabel="iteration", ylabel="probability", title="Collisions", ylim=(0, None))
    for ax in (ax_cost, ax_coll):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    r0 = records[0]
    fig.suptitle(f"{r0['run']}: {r0['algorithm']} on {r0['task']}, M={r0['M']}, L={r0['L']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_trajectories(run_dir: Path, out_dir: Path, n_rollouts: int = 60) -> list[Path]:
    from rollout_worker.tasks import make_task
    from rollout_worker.tasks.figures import plot_rollouts

    records = ckpt.read_progress(run_dir)
    if not records:
        raise ValueError(f"{run_dir} has no progress yet")
    task = make_task(ckpt.read_json(run_dir / ckpt.CONFIG)["task_spec"])
    out = []
    for name, rec in (("first", records[0]), ("last", records[-1])):
        mu, factor = np.array(rec["policy"]["mu"]), np.array(rec["policy"]["factor"])
        sigma = factor if factor.ndim == 1 else np.sqrt(np.diag(factor @ factor.T))
        path = out_dir / f"trajectories_{name}.png"
        plot_rollouts(task, mu, sigma, n_rollouts, path, title=f"{rec['algorithm']}, iteration {rec['iteration']}")
        out.append(path)
    return out
