"""Trajectory figures say what they show: each outcome in the legend with its count, the drawn rollouts'
mean cost and collisions in the title (recomputed here from an independent simulation), the goal and
the start region drawn, for the car (2D) and the quadrotor (top view)."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from matplotlib.patches import Circle, Rectangle

from props.sampling import SamplingPlan, context_seeds, draw_gains
from rollout_worker.tasks import default_task
from rollout_worker.tasks.figures import (
    GOAL_RADIUS,
    plot_rollouts,
    rollouts_figure,
    simulate_rollouts,
)

# The final policy of `props-coord start` on the car, seed 0, iteration 99 (docs/vehicles.md, "Why
# learned car rollouts circled the field"): on the static set its 60 figure rollouts have all three
# outcomes, so every legend entry is exercised with a non-zero count.
LEARNED_MU = np.array([0.017, 1.565, 3.084, 4.577])
LEARNED_SIGMA = np.array([0.024, 0.173, 0.124, 0.114])
N = 60


def independent_outcomes(task, mu, sigma, n, seed):
    """What the figure must claim, recomputed without figures.py: the same draws, the same seeds."""
    static = task.with_static_obstacles()
    gains = draw_gains(SamplingPlan(mu, sigma), seed, 0, range(n))
    seeds = context_seeds(seed, 0, range(n))
    res = static.simulate(gains, seeds, trajectories=True)
    axes = list(task.position_axes)
    goal = np.asarray(static.contexts(seeds).goal)[:, :len(axes)]
    end = np.linalg.norm(res.trajectories[:, -1, axes] - goal, axis=1)
    reached = ~res.collided & (end <= GOAL_RADIUS)
    return res, int(reached.sum()), int((~res.collided & ~reached).sum()), int(res.collided.sum())


def legend_texts(fig) -> list[str]:
    return [t.get_text() for t in fig.axes[0].get_legend().get_texts()]


@pytest.fixture(scope="module")
def car_figure():
    task = default_task("car")
    r = simulate_rollouts(task, LEARNED_MU, LEARNED_SIGMA, N, seed=0)
    return task, r, rollouts_figure(r, "props, iteration 99")


def test_the_legend_names_each_outcome_with_its_count(car_figure):
    task, _, fig = car_figure
    _, reached, timed_out, collided = independent_outcomes(task, LEARNED_MU, LEARNED_SIGMA, N, 0)
    assert reached > 0 and timed_out > 0 and collided > 0 and reached + timed_out + collided == N
    texts = legend_texts(fig)
    assert texts[:3] == [f"{reached} reached the goal", f"{timed_out} timed out (ended > 0.5 m away)",
                         f"{collided} collided (x: where)"]
    assert "obstacles" in texts and "start of a rollout" in texts
    assert any(t.startswith("start region") for t in texts)
    assert any(t.startswith("goal (10, 0) m") and "0.5 m" in t for t in texts)
    # The drawn paths carry the outcome's colour: as many red paths as collisions.
    paths = [line for line in fig.axes[0].get_lines() if len(line.get_xdata()) == task.n_steps + 1]
    assert len(paths) == N
    assert sum(line.get_color() == "tab:red" for line in paths) == collided
    assert sum(line.get_color() == "tab:orange" and line.get_linestyle() == "--" for line in paths) == timed_out


def test_the_title_gives_the_mean_cost_and_collision_rate_of_the_drawn_rollouts(car_figure):
    task, r, fig = car_figure
    res, reached, _, collided = independent_outcomes(task, LEARNED_MU, LEARNED_SIGMA, N, 0)
    title = fig.axes[0].get_title()
    assert title.startswith("props, iteration 99: car, 60 rollouts of gains drawn from the policy, static obstacle set 'car-fig2'")
    assert f"mean cost {res.costs.mean():.2f} (b = 20)" in title
    assert f"collisions {collided}/{N} = {100 * collided / N:.1f}%" in title
    assert f"reached the goal {reached}/{N}" in title
    assert r.mean_cost == res.costs.mean() and r.collision_rate == res.collided.mean()


def test_the_goal_and_the_start_region_are_drawn(car_figure):
    task, _, fig = car_figure
    ax = fig.axes[0]
    x0, x1, y0, y1 = task.params.start_region
    regions = [p for p in ax.patches if isinstance(p, Rectangle) and p.get_xy() == (x0, y0)]
    assert len(regions) == 1 and regions[0].get_width() == x1 - x0 and regions[0].get_height() == y1 - y0
    (star,) = [line for line in ax.get_lines() if line.get_marker() == "*"]
    assert (star.get_xdata()[0], star.get_ydata()[0]) == task.params.goal
    (tolerance,) = [p for p in ax.patches if isinstance(p, Circle) and not p.get_fill()]
    assert tolerance.center == task.params.goal and tolerance.radius == GOAL_RADIUS
    assert ax.get_xlabel() == "x [m]" and ax.get_ylabel() == "y [m]"


def test_plot_rollouts_writes_the_png_and_returns_the_title_numbers(tmp_path):
    task = default_task("car")
    out = plot_rollouts(task, LEARNED_MU, LEARNED_SIGMA, 12, tmp_path / "fig2.png", seed=3)
    res, reached, timed_out, collided = independent_outcomes(task, LEARNED_MU, LEARNED_SIGMA, 12, 3)
    assert (tmp_path / "fig2.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out["reached"], out["timed_out"], out["collided"]) == (reached, timed_out, collided)
    assert out["mean_cost"] == res.costs.mean() and f"mean cost {res.costs.mean():.2f}" in out["title"]


def test_a_full_covariance_factor_is_drawn_as_published():
    task = default_task("car")
    factor = np.tril(np.full((4, 4), 0.05)) + np.diag(LEARNED_SIGMA)
    r = simulate_rollouts(task, LEARNED_MU, factor, 8, seed=2)
    assert np.array_equal(r.gains, draw_gains(SamplingPlan(LEARNED_MU, factor), 2, 0, range(8)))


def test_the_quadrotor_is_drawn_from_above_with_its_start_box_and_3d_goal():
    task = default_task("quadrotor")
    mu, sigma = task.default_policy()
    r = simulate_rollouts(task, mu, sigma, 4, seed=0)
    fig = rollouts_figure(r)
    res, reached, timed_out, collided = independent_outcomes(task, mu, sigma, 4, 0)
    texts = legend_texts(fig)
    assert texts[:3] == [f"{reached} reached the goal", f"{timed_out} timed out (ended > 0.5 m away)",
                         f"{collided} collided (x: where)"]
    assert any(t.startswith("goal (10, 0, 2) m") for t in texts)
    assert "obstacles (footprints, top view)" in texts
    title = fig.axes[0].get_title()
    assert f"mean cost {res.costs.mean():.2f} (b = 50)" in title and f"collisions {collided}/4" in title
    ax = fig.axes[0]
    p = task.params
    assert any(isinstance(q, Rectangle) and q.get_xy() == (p.start_lo[0], p.start_lo[1])
               and q.get_width() == p.start_hi[0] - p.start_lo[0] for q in ax.patches)
    assert "top view" in ax.get_xlabel()


def test_a_task_without_positions_has_no_trajectory_figure():
    task = default_task("quadratic")
    mu, sigma = task.default_policy()
    with pytest.raises(ValueError, match="position_axes"):
        simulate_rollouts(task, mu, sigma, 2)
