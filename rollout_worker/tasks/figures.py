"""Trajectory figures like the paper's Fig. 2 and Fig. 4: a policy's rollouts on a static obstacle set,
as a PNG that says what it shows (outcomes in the legend, the drawn rollouts' cost and collisions in
the title, the goal and the start region drawn).

    plot_rollouts(task, mu, sigma, n_rollouts, path)           gains drawn from N(mu, diag(sigma^2))
                                                                (or N(mu, F F^T) for a factor F (d, d))
    plot_rollouts(task, gains=xi (n, d), path=path)            given gains, one rollout each
    simulate_rollouts(...) -> Rollouts; rollouts_figure(Rollouts) -> Figure   the two halves, for tests

Each rollout is one of three outcomes, by where it ends (the terminal cost sees the last state, and a
rollout runs its whole horizon: nothing stops it at the goal):
    collided    the task's flag (a collision ends the rollout, the state frozen where it hit)
    reached     not collided, last position within `goal_radius` (0.5 m) of the goal
    timed out   neither: the horizon ended with the vehicle elsewhere

Works for any task that offers (duck-typed, no base-class change needed):
    simulate(gains, seeds, trajectories=True)   -> SimResult with trajectories (B, T+1, d)
    position_axes                               trajectory columns of the position: (x, y) or (x, y, z)
    contexts(seeds)                             -> contexts.ContextBatch (obstacles and goal to draw)
    cost_bound                                  b, shown beside the mean cost
    with_static_obstacles()                     optional: the task on its named static obstacle set
    start_region_xy() -> (x_lo, x_hi, y_lo, y_hi)   optional; else read from params.start_region
                                                (the car) or params.start_lo / start_hi (the quadrotor)
A 3D task (position_axes of length 3) is drawn from above: the x-y projection of paths, obstacle
footprints and start region; "reached" still uses the 3D distance to the goal.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .contexts import BOX, NONE, ContextBatch, ObstacleSet

GOAL_RADIUS = 0.5  # m: a rollout that ends this close to the goal reached it
REACHED, TIMED_OUT, COLLIDED = "reached", "timed out", "collided"
OUTCOME_STYLE = {  # colour-blind safe pair for the two non-collided outcomes; red as in the paper's Fig. 2
    REACHED: {"color": "tab:blue", "linestyle": "-"},
    TIMED_OUT: {"color": "tab:orange", "linestyle": "--"},
    COLLIDED: {"color": "tab:red", "linestyle": "-"},
}
OBSTACLE_STYLE = {"facecolor": "0.55", "edgecolor": "0.2", "linewidth": 0.8}


@dataclass(frozen=True)
class Rollouts:
    """What a trajectory figure draws: n rollouts of one policy and everything its title claims.

    gains (n, d) as simulated, seeds (n,) the context seeds, costs (n,), collided (n,), outcome (n,)
    of REACHED / TIMED_OUT / COLLIDED, paths (n, T+1, 2 or 3) positions, contexts their contexts."""

    task: object
    gains: np.ndarray
    seeds: np.ndarray
    costs: np.ndarray
    collided: np.ndarray
    outcome: np.ndarray
    paths: np.ndarray
    contexts: ContextBatch
    static: bool
    policy: str  # how the gains were chosen, for the title
    goal_radius: float

    @property
    def n(self) -> int:
        return int(self.gains.shape[0])

    def count(self, outcome: str) -> int:
        return int(np.sum(self.outcome == outcome))

    @property
    def mean_cost(self) -> float:
        return float(np.mean(self.costs)) if self.n else float("nan")

    @property
    def collision_rate(self) -> float:
        return float(np.mean(self.collided)) if self.n else 0.0


def outcomes(paths: np.ndarray, goal: np.ndarray, collided: np.ndarray, goal_radius: float = GOAL_RADIUS) -> np.ndarray:
    """(n,) REACHED / TIMED_OUT / COLLIDED from paths (n, T+1, k), goals (n, >= k), collided (n,)."""
    k = paths.shape[-1]
    end = np.linalg.norm(paths[:, -1, :] - np.asarray(goal)[:, :k], axis=1)
    return np.where(collided, COLLIDED, np.where(end <= goal_radius, REACHED, TIMED_OUT))


def start_region_xy(task) -> tuple[float, float, float, float] | None:
    """(x_lo, x_hi, y_lo, y_hi) of the start positions the task samples, or None if it does not say."""
    if hasattr(task, "start_region_xy"):
        return tuple(float(v) for v in task.start_region_xy())
    p = getattr(task, "params", None)
    if p is not None and len(getattr(p, "start_region", ())) == 4:
        return tuple(float(v) for v in p.start_region)
    if p is not None and hasattr(p, "start_lo") and hasattr(p, "start_hi"):
        return (float(p.start_lo[0]), float(p.start_hi[0]), float(p.start_lo[1]), float(p.start_hi[1]))
    return None


def simulate_rollouts(task, mu=None, sigma=None, n_rollouts: int = 50, *, gains=None, seed: int = 0,
                      static: bool = True, goal_radius: float = GOAL_RADIUS) -> Rollouts:
    """Simulate the rollouts a figure draws.

    Gains: `gains` (n, d) if given (one rollout each); else n_rollouts draws from N(mu, diag(sigma^2))
    (seeded by `seed`; sigma may also be a lower-triangular factor F (d, d): N(mu, F F^T)), or mu
    itself for every rollout when sigma is None. Contexts: n_rollouts
    seeds derived from `seed`; with `static` the task's static obstacle set (random starts)."""
    from props.sampling import SamplingPlan, context_seeds, draw_gains

    if getattr(task, "position_axes", None) is None:
        raise ValueError(f"task {getattr(task, 'name', task)!r} declares no position_axes: no trajectory figure")
    static = static and hasattr(task, "with_static_obstacles")
    if static:
        task = task.with_static_obstacles()
    if gains is not None:
        gains = np.atleast_2d(np.asarray(gains, dtype=np.float64))
        policy = "given gains"
    elif mu is None:
        raise ValueError("plot_rollouts needs mu (and optionally sigma) or gains")
    elif sigma is None:
        gains = np.tile(np.asarray(mu, dtype=np.float64), (n_rollouts, 1))
        policy = "the mean gains"
    else:
        gains = draw_gains(SamplingPlan(np.asarray(mu, dtype=np.float64), np.asarray(sigma, dtype=np.float64)),
                           seed, 0, np.arange(n_rollouts))
        policy = "gains drawn from the policy"
    n = gains.shape[0]
    seeds = context_seeds(seed, 0, np.arange(n))
    res = task.simulate(gains, seeds, trajectories=True)
    if res.trajectories is None:
        raise ValueError(f"task {getattr(task, 'name', task)!r} returned no trajectories")
    ctxs = task.contexts(seeds)
    paths = np.asarray(res.trajectories)[:, :, list(task.position_axes)]
    collided = np.asarray(res.collided, dtype=bool)
    return Rollouts(task=task, gains=gains, seeds=seeds, costs=np.asarray(res.costs, dtype=np.float64), collided=collided,
                    outcome=outcomes(paths, np.asarray(ctxs.goal), collided, goal_radius), paths=paths, contexts=ctxs,
                    static=static, policy=policy, goal_radius=goal_radius)


def _draw_obstacles(ax, obstacles: ObstacleSet, alpha: float = 1.0) -> None:
    from matplotlib.patches import Circle, Rectangle
    from matplotlib.transforms import Affine2D

    for j in range(len(obstacles)):
        kind = int(obstacles.kind[j])
        if kind == NONE:
            continue
        cx, cy = obstacles.center[j, :2]
        sx, sy = obstacles.size[j, :2]
        style = {**OBSTACLE_STYLE, "alpha": alpha, "zorder": 1}
        if kind == BOX:
            rect = Rectangle((-sx, -sy), 2 * sx, 2 * sy, **style)
            rect.set_transform(Affine2D().rotate(float(obstacles.yaw[j])).translate(cx, cy) + ax.transData)
            ax.add_patch(rect)
        else:  # sphere or cylinder: a disc seen from above
            ax.add_patch(Circle((cx, cy), sx, **style))


def title_lines(r: Rollouts, title: str | None = None) -> str:
    """The figure's title: what is drawn, then the drawn rollouts' own numbers (recomputable from r)."""
    name = getattr(r.task, "name", "task")
    named = getattr(getattr(r.task, "params", None), "obstacle_set", None)
    where = ("static obstacle set" + (f" {named!r}" if isinstance(named, str) else "")) if r.static \
        else "each rollout's own random obstacles"
    head = f"{title}: " if title else ""
    k = r.count(COLLIDED)
    b = getattr(r.task, "cost_bound", None)
    bound = f" (b = {b:g})" if b is not None else ""
    return (f"{head}{name}, {r.n} rollouts of {r.policy}, {where}\n"
            f"mean cost {r.mean_cost:.2f}{bound}, collisions {k}/{r.n} = {100 * r.collision_rate:.1f}%, "
            f"reached the goal {r.count(REACHED)}/{r.n}")


def rollouts_figure(r: Rollouts, title: str | None = None):
    """The figure of `r`: paths coloured by outcome, obstacles, start region, goal; legend outside."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Patch, Rectangle

    fig = Figure(figsize=(10.5, 5.8), dpi=120, layout="constrained")
    ax = fig.subplots()
    if r.static:
        _draw_obstacles(ax, r.contexts.obstacles[0])
    else:  # every rollout met its own obstacles: overlay them, faintly
        for i in range(len(r.contexts)):
            _draw_obstacles(ax, r.contexts.obstacles[i], alpha=max(0.08, 1.0 / max(r.n, 1)))
    region = start_region_xy(r.task)
    if region is not None:
        x0, x1, y0, y1 = region
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor="tab:green", alpha=0.08, edgecolor="tab:green",
                               linestyle=":", linewidth=1.2, zorder=0))
    order = np.argsort([{REACHED: 0, TIMED_OUT: 1, COLLIDED: 2}[o] for o in r.outcome], kind="stable")
    for i in order:  # collided last, drawn on top
        xy, style = r.paths[i], OUTCOME_STYLE[r.outcome[i]]
        ax.plot(xy[:, 0], xy[:, 1], linewidth=0.9, alpha=0.75, zorder=2, **style)
        ax.plot(xy[0, 0], xy[0, 1], "o", color=style["color"], markersize=2.5, zorder=3)
        if r.outcome[i] == COLLIDED:
            ax.plot(xy[-1, 0], xy[-1, 1], "x", color="darkred", markersize=5, zorder=4)
    goal = np.asarray(r.contexts.goal[0], dtype=np.float64)
    k = r.paths.shape[-1]
    goal_text = ", ".join(f"{g:g}" for g in goal[:k])
    ax.add_patch(Circle((goal[0], goal[1]), r.goal_radius, fill=False, edgecolor="k", linestyle="--", linewidth=0.8, zorder=5))
    ax.plot(goal[0], goal[1], marker="*", color="gold", markeredgecolor="k", markersize=16, zorder=6, linestyle="none")

    handles = [Line2D([], [], linewidth=1.5, **OUTCOME_STYLE[REACHED], label=f"{r.count(REACHED)} reached the goal"),
               Line2D([], [], linewidth=1.5, **OUTCOME_STYLE[TIMED_OUT],
                      label=f"{r.count(TIMED_OUT)} timed out (ended > {r.goal_radius:g} m away)"),
               Line2D([], [], linewidth=1.5, **OUTCOME_STYLE[COLLIDED], marker="x", markeredgecolor="darkred",
                      label=f"{r.count(COLLIDED)} collided (x: where)"),
               Line2D([], [], linestyle="none", marker="o", color="0.3", markersize=3, label="start of a rollout"),
               Patch(**OBSTACLE_STYLE, label="obstacles" + (" (footprints, top view)" if k == 3 else "")
                     + ("" if r.static else " (overlaid)"))]
    if region is not None:
        handles.append(Patch(facecolor="tab:green", alpha=0.3, edgecolor="tab:green", linestyle=":",
                             label="start region (starts uniform in it,\nclear of obstacles)"))
    handles.append(Line2D([], [], linestyle="none", marker="*", color="gold", markeredgecolor="k", markersize=12,
                          label=f"goal ({goal_text}) m, reached\nwithin {r.goal_radius:g} m (dashed)"))
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8.5, frameon=False)
    ax.set_title(title_lines(r, title), fontsize=10)
    ax.set_xlabel("x [m]" + (" (top view: z not shown)" if k == 3 else ""))
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.grid(True, linewidth=0.3, alpha=0.5)
    return fig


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
    goal_radius: float = GOAL_RADIUS,
) -> dict:
    """Simulate and draw rollouts (see simulate_rollouts for the gains and contexts); `title` leads
    the figure's title, which always ends with the drawn rollouts' numbers. Returns {"path",
    "collision_rate", "mean_cost", "n", "reached", "timed_out", "collided", "title"}."""
    r = simulate_rollouts(task, mu, sigma, n_rollouts, gains=gains, seed=seed, static=static, goal_radius=goal_radius)
    fig = rollouts_figure(r, title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return {"path": str(path), "collision_rate": r.collision_rate, "mean_cost": r.mean_cost, "n": r.n,
            "reached": r.count(REACHED), "timed_out": r.count(TIMED_OUT), "collided": r.count(COLLIDED),
            "title": fig.axes[0].get_title()}


__all__ = ["COLLIDED", "GOAL_RADIUS", "REACHED", "TIMED_OUT", "Rollouts", "outcomes", "plot_rollouts", "rollouts_figure",
           "simulate_rollouts", "start_region_xy", "title_lines"]
