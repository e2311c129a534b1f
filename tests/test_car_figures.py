"""Trajectory figures (paper Fig. 2 / Fig. 4): a PNG of a policy's rollouts on the static obstacle set."""
from __future__ import annotations

import numpy as np
import pytest

from props.sampling import SamplingPlan, context_seeds, draw_gains
from rollout_worker.tasks import default_task
from rollout_worker.tasks.figures import plot_rollouts


def _is_png(path) -> bool:
    with open(path, "rb") as f:
        return f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_car_rollouts_figure_is_a_png_with_the_collision_rate(tmp_path):
    task = default_task("car")
    mu, sigma = task.default_policy()
    out = plot_rollouts(task, mu, sigma, 12, tmp_path / "fig2.png", seed=1)
    assert _is_png(out["path"]) and out["n"] == 12
    # The numbers are those of the rollouts drawn: gains from N(mu, sigma^2) and contexts by the
    # figure's seed, on the static obstacle set (the default policy collides there often, not always).
    drawn = task.with_static_obstacles().simulate(draw_gains(SamplingPlan(mu, sigma), 1, 0, range(12)),
                                                  context_seeds(1, 0, range(12)))
    assert out["collision_rate"] == drawn.collided.mean() and 0.0 < out["collision_rate"] < 1.0
    assert out["mean_cost"] == drawn.costs.mean()
    # The same seed draws the same rollouts: the figure's numbers are reproducible.
    again = plot_rollouts(task, mu, sigma, 12, tmp_path / "again.png", seed=1)
    assert again["collision_rate"] == out["collision_rate"] and again["mean_cost"] == out["mean_cost"]


def test_figure_takes_explicit_gains_or_a_deterministic_mean(tmp_path):
    task = default_task("car")
    gains = np.array([[0.72, 0.75, 7.0, 8.1], [0.5, 1.0, 0.0, 0.0]])
    out = plot_rollouts(task, gains=gains, path=tmp_path / "g.png")
    assert out["n"] == 2 and _is_png(out["path"])
    drawn = task.with_static_obstacles().simulate(gains, context_seeds(0, 0, range(2)))
    assert out["collision_rate"] == drawn.collided.mean() and out["mean_cost"] == drawn.costs.mean()
    out = plot_rollouts(task, mu=gains[0], n_rollouts=3, path=tmp_path / "m.png", static=False)
    assert out["n"] == 3
    with pytest.raises(ValueError, match="mu"):
        plot_rollouts(task, path=tmp_path / "x.png")

# Legends, titles, the goal and start region, and the quadrotor's top view: tests/test_trajectory_figures.py.
