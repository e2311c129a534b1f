"""Figures of an evaluation (PNG, matplotlib Agg): the paper's Fig. 6 (convergence of every algorithm),
Figs. 3 and 5 (the reference's predicted bound against the next batch's cost), Figs. 2 and 4
(trajectories of the first and final policy, through coordinator.plots), and the test costs."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..plots import VACUOUS_STYLE

COLORS = {"props": "tab:red", "rwr": "tab:blue", "reps": "tab:green", "pgpe": "tab:purple", "lsfd": "tab:orange", "cmaes": "tab:brown"}
PANELS = (
    ("cost", "Empirical cost", "cost"),
    ("collision_rate", "Probability of collision", "probability"),
    ("bound_cost", "In-run bound on cost (eq. 5)", "cost"),
    ("bound_collision", "In-run bound on P(collision) (eq. 5)", "probability"),
)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _band(ax, x, values: np.ndarray, color: str, label: str) -> None:
    """Mean over trials with a min-max band. A NaN (undefined) in any trial leaves a gap there."""
    with np.errstate(invalid="ignore"):
        mean, lo, hi = values.mean(axis=0), values.min(axis=0), values.max(axis=0)
    ax.plot(x, mean, color=color, label=label, linewidth=1.4, marker="." if np.isnan(mean).any() else None, markersize=3)
    ax.fill_between(x, lo, hi, color=color, alpha=0.18, linewidth=0)


def plot_convergence(ec, curves: dict, path: Path, b: float | None = None) -> Path:
    """Fig. 6 as a PNG (convergence_figure)."""
    plt = _plt()
    fig = convergence_figure(ec, curves, b)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def convergence_figure(ec, curves: dict, b: float | None = None):
    """Fig. 6: one panel per quantity, one curve per algorithm (mean, min/max band over trials)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 4, figsize=(18, 4.2))
    x = np.arange(ec.iterations)
    # A bound above b (cost) or 1 (probability) says no more than the trivial bound: it is drawn as
    # that, so one vacuous trial (LSFD's reach 1e16) does not swamp the mean of the others.
    cap = {"bound_cost": b, "bound_collision": 1.0}
    for ax, (key, title, ylabel) in zip(axes, PANELS):
        for alg in ec.algorithms:
            values = curves[alg][key]
            if cap.get(key) is not None:
                vacuous = _vacuous(values, cap[key])
                values = np.minimum(values, cap[key])  # NaN (undefined) stays NaN
                if vacuous.any():  # marked, so that a band at the ceiling is not read as a computed bound
                    ax.plot(x[vacuous], np.full(vacuous.sum(), cap[key]), color=COLORS.get(alg, "k"),
                            label=f"{alg.upper()}: vacuous (>= {cap[key]:g}) in some trial", **VACUOUS_STYLE)
            _band(ax, x, values, COLORS.get(alg, "k"), alg.upper())
        ax.set(title=title, xlabel="iteration", ylabel=ylabel)
        if ylabel == "probability":
            ax.set_ylim(0, 1.02)
        else:
            ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    if b is not None:
        axes[0].set_ylim(0, 1.02 * b)
        axes[2].set_ylim(0, 1.02 * b)
    axes[0].legend(fontsize=8)
    for ax in axes[2:]:
        if any(line.get_label().endswith("in some trial") for line in ax.get_lines()):
            ax.legend(fontsize=7)
    # The in-run bounds are on the data that chose each policy: no probability is claimed for them here
    # (the held-out certificates of Table III are the claims).
    fig.suptitle(f"{ec.task}: {ec.trials} trials, M = {ec.M}, L = {ec.L}, delta = {ec.delta}; mean, min-max band; "
                 f"gaps: bound undefined in some trial; bounds above b = {b:g} (or 1) drawn at b (or 1); in-run bounds: "
                 f"not a guarantee, not robust to lies" if b is not None else
                 f"{ec.task}: {ec.trials} trials (gaps: bound undefined in some trial; in-run bounds: not a guarantee)")
    fig.tight_layout()
    return fig


def _vacuous(values: np.ndarray, ceiling: float) -> np.ndarray:
    """Iterations where some trial's bound is at or above its trivial value (NaN, undefined, is not)."""
    with np.errstate(invalid="ignore"):
        return np.any(np.nan_to_num(values, nan=-np.inf) >= ceiling, axis=0)


def plot_bound(ec, training: dict, path: Path, b: float | None = None) -> Path | None:
    """Figs. 3, 5: the reference's predicted bound for nu_{i+1} against the empirical cost of the batch
    nu_{i+1} drew; the collision rate and its bound beside it. Bounds at or above b (or 1) are drawn
    at b (or 1) as hollow markers: vacuous, not numbers."""
    from .stats import convergence

    ref = ec.reference
    c = convergence(training[ref], ec.iterations)
    if np.all(np.isnan(c["predicted_bound"])):
        return None
    plt = _plt()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 4.4))
    x = np.arange(ec.iterations)
    marked, vacuous_marked = False, {}
    for t in range(ec.trials):
        bold = t == 0
        kw = dict(linewidth=1.5 if bold else 0.7, alpha=1.0 if bold else 0.3)
        ax.plot(x, c["cost"][t], color="tab:blue", label="empirical cost of the batch" if bold else None, **kw)
        predicted = c["predicted_bound"][t] if b is None else np.minimum(c["predicted_bound"][t], b)
        ax.plot(x, predicted, color="tab:red", label="in-run bound predicted for its policy (eq. 5)" if bold else None, **kw)
        over = c["cost"][t] > c["predicted_bound"][t]
        if over.any():
            ax.plot(x[over], c["cost"][t][over], "kx", markersize=6, label=None if marked else "bound exceeded")
            marked = True
        ax2.plot(x, c["collision_rate"][t], color="tab:blue", label="collision rate of the batch" if bold else None, **kw)
        ax2.plot(x, np.minimum(c["bound_collision"][t], 1.0), color="tab:red", label="in-run bound on P(collision) (eq. 5)" if bold else None, **kw)
        for a, values, ceiling in ((ax, c["predicted_bound"][t], b), (ax2, c["bound_collision"][t], 1.0)):
            vacuous = _vacuous(values[None, :], ceiling) if ceiling is not None else np.zeros(x.size, bool)
            if vacuous.any():
                a.plot(x[vacuous], np.full(vacuous.sum(), ceiling), color="tab:red",
                       label=None if vacuous_marked.get(id(a)) else "bound vacuous (at or above its trivial value)", **VACUOUS_STYLE)
                vacuous_marked[id(a)] = True
    ax.set(title=f"{ref.upper()} on {ec.task}: bound vs next batch's cost", xlabel="iteration", ylabel="cost")
    ax2.set(title="Collisions", xlabel="iteration", ylabel="probability", ylim=(0, 1.02))
    ax.set_ylim(bottom=0)
    for a in (ax, ax2):
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_test(ec, results_algorithms: dict, path: Path) -> Path:
    """Per-trial mean test cost and collision probability of each algorithm's final policies."""
    plt = _plt()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    for i, alg in enumerate(ec.algorithms):
        a = results_algorithms[alg]
        col = COLORS.get(alg, "k")
        jitter = np.linspace(-0.15, 0.15, ec.trials) if ec.trials > 1 else np.zeros(1)
        ax.plot(i + jitter, a["test_cost_per_trial"], "o", color=col, alpha=0.7)
        ax.hlines(np.mean(a["test_cost_per_trial"]), i - 0.3, i + 0.3, color=col)
        ax2.plot(i + jitter, a["test_collision_per_trial"], "o", color=col, alpha=0.7)
        ax2.hlines(np.mean(a["test_collision_per_trial"]), i - 0.3, i + 0.3, color=col)
    for a, title in ((ax, "mean test cost per trial"), (ax2, "collision probability per trial")):
        a.set_xticks(range(len(ec.algorithms)), [x.upper() for x in ec.algorithms])
        a.set_title(f"{ec.task}: {title} (K = {ec.test_contexts})")
        a.grid(alpha=0.3, axis="y")
        a.set_ylim(bottom=0)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def all_figures(ec, eval_dir: Path, curves: dict, training: dict, results_algorithms: dict | None = None,
                b: float | None = None) -> dict[str, Path]:
    from ..plots import plot_trajectories
    from .paths import train_dir

    out_dir = Path(eval_dir) / "figures"
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"convergence": plot_convergence(ec, curves, out_dir / "convergence.png", b)}
    bound = plot_bound(ec, training, out_dir / "bound.png", b)
    if bound is not None:
        paths["bound"] = bound
    if results_algorithms is not None:
        paths["test"] = plot_test(ec, results_algorithms, out_dir / "test.png")
    try:
        first, last = plot_trajectories(train_dir(eval_dir, ec.reference, 0), out_dir, 60)
        paths["trajectories_first"], paths["trajectories_last"] = first, last
    except (ValueError, AttributeError):  # a task without trajectories (the synthetic quadratic)
        pass
    return paths
