"""Trajectory figures like the paper's Fig. 2 and Fig. 4: a policy's rollouts on a static obstacle set,
collided ones in red, as a PNG.

    plot_rollouts(task, mu, sigma, n_rollouts, path)           gains drawn from N(mu, diag(sigma^2))
    plot_rollouts(task, gains=xi (n, d), path=path)            given gains, one rollout each

Works for any task that offers (duck-typed, no base-class change needed):
    simulate(gains, seeds, trajectories=True)   -> SimResult with trajectories (B, T+1, d)
    position_axes                               trajectory columns of the position: (x, y) or (x, y, z)
    contexts(seeds)                             -> contexts.ContextBatch (obstacles and goal to draw)
    with_static_obstacles()                     optional: the task on its named static obstacle set
A 3D task (position_axes of length 3) is drawn from above: the x-y projection of paths and obstacles.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .contexts import BOX, NONE, ObstacleSet


def _draw_obstacles(ax, obstacles: ObstacleSet) -> None:
    from matplotlib.patches import Circle, Rectangle
    from matplotlib.transforms import Affine2D

    for j in range(len(obstacles)):
        kind = int(obstacles.kind[j])
        if kind == NONE:
            continue
        cx, cy = obstacles.center[j, :2]
        sx, sy = obstacles.size[j, :2]
        style = dict(facecolor="0.55", edgecolor="0.2", linewidth=0.8, zorder=1)
        if kind == BOX:
            rect = Rectangle((-sx, -sy), 2 * sx, 2 * sy, **style)
            rect.set_transform(Affine2D().rotate(float(obstacles.yaw[j])).translate(cx, cy) + ax.transData)
            ax.add_patch(rect)
        else:  # sphere or cylinder: a disc seen from above
            ax.add_patch(Circle((cx, cy), sx, **style))


def plot_rollouts(
    task,
    mu=None,
    sigma=None,
    n_rollouts: int = 50,
    path: str | Path = "rollouts.png",
    *,
    gains=None,
    seed: int = 0,
    static: bool = True,
    title: str | None = None,
) -> dict:
    """Simulate and draw rollouts; returns {"path", "collision_rate", "mean_cost", "n"}.

    Gains: `gains` (n, d) if given (one rollout each); else n_rollouts draws from N(mu, diag(sigma^2))
    (seeded by `seed`), or mu itself for every rollout when sigma is None. Contexts: n_rollouts
    seeds derived from `seed`; with `static` the task's static obstacle set (random starts)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from props.sampling import SamplingPlan, context_seeds, draw_gains

    if static and hasattr(task, "with_static_obstacles"):
        task = task.with_static_obstacles()
    if gains is not None:
        gains = np.atleast_2d(np.asarray(gains, dtype=np.float64))
        n_rollouts = gains.shape[0]
    elif mu is None:
        raise ValueError("plot_rollouts needs mu (and optionally sigma) or gains")
    elif sigma is None:
        gains = np.tile(np.asarray(mu, dtype=np.float64), (n_rollouts, 1))
    else:
        gains = draw_gains(SamplingPlan(np.asarray(mu, dtype=np.float64), np.asarray(sigma, dtype=np.float64)),
                           seed, 0, np.arange(n_rollouts))
    seeds = context_seeds(seed, 0, np.arange(n_rollouts))
    res = task.simulate(gains, seeds, trajectories=True)
    if res.trajectories is None:
        raise ValueError(f"task {getattr(task, 'name', task)!r} returned no trajectories")
    axes = tuple(getattr(task, "position_axes", (0, 1)))[:2]  # 3D: top view
    ctxs = task.contexts(seeds)

    fig, ax = plt.subplots(figsize=(8, 5.5), dpi=120)
    obstacle_sets = [ctxs.obstacles[0]] if static else [ctxs.obstacles[i] for i in range(len(ctxs))]
    for obs in obstacle_sets:
        _draw_obstacles(ax, obs)
    for i in np.argsort(res.collided, kind="stable"):  # collided last, drawn on top
        xy = res.trajectories[i][:, axes]
        color = "tab:red" if res.collided[i] else "tab:blue"
        ax.plot(xy[:, 0], xy[:, 1], color=color, linewidth=0.9, alpha=0.75, zorder=2)
        ax.plot(xy[0, 0], xy[0, 1], "o", color=color, markersize=2.5, zorder=3)
        if res.collided[i]:
            ax.plot(xy[-1, 0], xy[-1, 1], "x", color="darkred", markersize=5, zorder=4)
    goal = np.asarray(ctxs.goal[0])
    ax.plot(goal[0], goal[1], marker="*", color="gold", markeredgecolor="k", markersize=16, zorder=5, linestyle="none")
    rate = float(np.mean(res.collided)) if n_rollouts else 0.0
    ax.set_title(title or f"{getattr(task, 'name', 'task')}: {n_rollouts} rollouts, collision prob.={100 * rate:.1f}%")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.grid(True, linewidth=0.3, alpha=0.5)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return {"path": str(path), "collision_rate": rate, "mean_cost": float(np.mean(res.costs)), "n": int(n_rollouts)}


__all__ = ["plot_rollouts"]
