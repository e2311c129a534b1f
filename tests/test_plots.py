"""The convergence figure tells the truth: bounds clipped at the trivial bound and shown as vacuous,
undefined bounds as gaps with their reason, the in-run bound named for what it is (no probability
claimed for it) and the held-out certificate drawn as the claim."""
from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from coordinator import checkpoint as ckpt  # noqa: E402
from coordinator.plots import convergence_figure, plot_convergence, plot_trajectories  # noqa: E402

B = 20.0
REASON = "sigma >= sqrt(2) min sigma_i: the Renyi divergence is infinite"
SPIKE, UNDEFINED = 2, 4


def record(it: int, cost_bound, collision_bound, reason=None, predicted=None) -> dict:
    """A props.progress/1 record with the fields plot_convergence reads (docs/protocol.md)."""
    return {
        "schema": "props.progress/1", "run": "reps-spike", "iteration": it, "time": 0.0,
        "algorithm": "reps", "task": "car", "M": 300, "L": 20, "delta": 0.05, "b": B,
        "cost": {"mean": 10.0 - it, "std": 1.0, "min": 5.0, "max": B},
        "collision_rate": 0.3,
        "bound": {"cost": cost_bound, "cost_alpha": 0.5, "collision": collision_bound, "collision_alpha": 0.5,
                  "undefined_reason": reason},
        "predicted_bound": predicted,
        "policy": {"mu": [0.0], "factor": [1.0], "gain_names": ["k1"]},
        "workers": 2, "rollouts_per_s": 1000.0, "batch_wall_s": 0.3, "elapsed_s": float(it),
        "rejected": {}, "leases": {},
    }


@pytest.fixture
def spiky_run(tmp_path):
    """A run directory whose progress has REPS's spike (36000 and 1815 with b = 20) and an undefined bound."""
    records = [record(i, 15.0 - i, 0.6 - 0.05 * i, predicted=14.0 - i if i else None) for i in range(6)]
    records[SPIKE] = record(SPIKE, 36000.0, 1815.0, predicted=25.0)
    records[UNDEFINED] = record(UNDEFINED, None, None, reason=REASON)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / ckpt.PROGRESS).write_text("".join(json.dumps(r) + "\n" for r in records))
    return run_dir


def lines_by_label(ax) -> dict:
    return {line.get_label(): line for line in ax.get_lines()}


def test_bounds_beyond_the_trivial_bound_are_drawn_as_vacuous_at_the_ceiling(spiky_run):
    fig = convergence_figure(ckpt.read_progress(spiky_run))
    ax_cost, ax_coll = fig.axes
    for ax, ceiling in ((ax_cost, B), (ax_coll, 1.0)):
        low, high = ax.get_ylim()
        assert low == 0 and high <= 1.05 * ceiling  # the spike does not rescale the axis
        for line in ax.get_lines():
            y = np.asarray(line.get_ydata(), float)
            assert np.all(y[np.isfinite(y)] <= ceiling), line.get_label()
        vacuous = [line for line in ax.get_lines() if "vacuous" in line.get_label()]
        assert vacuous, "no vacuous marker"
        (bound_vacuous,) = [line for line in vacuous if line.get_label().startswith("bound vacuous")]
        assert list(bound_vacuous.get_xdata()) == [SPIKE] and list(bound_vacuous.get_ydata()) == [ceiling]
        assert bound_vacuous.get_markerfacecolor() == "none"  # hollow: not a measured value
    assert "bound vacuous (>= b = 20)" in lines_by_label(ax_cost)
    assert "bound vacuous (>= 1)" in lines_by_label(ax_coll)
    predicted = lines_by_label(ax_cost)["predicted bound vacuous (>= b = 20)"]
    assert list(predicted.get_xdata()) == [SPIKE]  # 25 > b: vacuous too


def test_an_undefined_bound_is_a_gap_that_says_why(spiky_run):
    fig = convergence_figure(ckpt.read_progress(spiky_run))
    ax_cost, ax_coll = fig.axes
    for ax, name in ((ax_cost, "in-run bound on cost"), (ax_coll, "in-run bound on P(collision)")):
        (bound,) = [line for line in ax.get_lines() if line.get_label().startswith(name)]
        y = np.asarray(bound.get_ydata(), float)
        assert np.isnan(y[UNDEFINED]) and np.isfinite(np.delete(y, UNDEFINED)).all()
        labels = ax.get_legend_handles_labels()[1]
        assert any("undefined" in label and REASON in label for label in labels), labels
        assert any(REASON in t.get_text() for t in ax.get_legend().get_texts())


def test_the_bounds_are_named_in_run_with_no_probability_claimed_for_them(spiky_run):
    fig = convergence_figure(ckpt.read_progress(spiky_run))
    labels = [label for ax in fig.axes for label in ax.get_legend_handles_labels()[1]]
    assert "in-run bound on cost (eq. 5, at delta/2 = 2.5%)" in labels
    assert "in-run bound on P(collision) (eq. 5, at delta/2 = 2.5%)" in labels
    assert not any("PAC" in label or "95%" in label for label in labels)
    title = fig.get_suptitle()
    # The policy was chosen on the data the in-run bound is computed on, which may hold lies no audit caught.
    assert "not a guarantee, not robust to lies" in title and "probability" not in title
    assert "The claim: none yet" in title


def test_the_held_out_certificate_is_drawn_as_the_claim_at_the_last_iteration(spiky_run):
    cert = {"claim": 2, "delta": 0.05, "delta_claim": 0.0076, "targets": [
        {"target": "policy", "K": 3000, "b": B, "cost_bound": 6.5, "collision_bound": 0.12},
        {"target": "controller", "K": 3000, "b": B, "cost_bound": 25.0, "collision_bound": 0.08}]}
    fig = convergence_figure(ckpt.read_progress(spiky_run), cert)
    ax_cost, ax_coll = fig.axes
    last = len(ckpt.read_progress(spiky_run)) - 1
    for ax, key, ceiling in ((ax_cost, "cost_bound", B), (ax_coll, "collision_bound", 1.0)):
        drawn = {label: line for label, line in lines_by_label(ax).items() if label.startswith("held-out certificate")}
        assert sorted(drawn) == sorted(
            f"held-out certificate, {t['target']} (K = 3000){' vacuous' if t[key] >= ceiling else ''}: the claim" for t in cert["targets"])
        for t in cert["targets"]:
            (line,) = [v for k, v in drawn.items() if k.startswith(f"held-out certificate, {t['target']} ")]
            assert list(line.get_xdata()) == [last] and list(line.get_ydata()) == [min(t[key], ceiling)]
    title = fig.get_suptitle()
    assert ("The claim: held-out certificate (claim 2, K = 3000, jointly w.p. >= 99.24%): policy: P(collision) <= 12%, "
            "E[cost] <= 6.5; controller: P(collision) <= 8%, E[cost] vacuous (>= 20)") in title


def test_plot_convergence_writes_the_png_the_plot_command_prints(spiky_run, tmp_path):
    path = tmp_path / "convergence.png"
    assert plot_convergence(spiky_run, path) == path
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_convergence_refuses_a_run_without_progress(tmp_path):
    with pytest.raises(ValueError, match="no progress"):
        plot_convergence(tmp_path, tmp_path / "convergence.png")


def test_plot_trajectories_draws_the_first_and_last_policy_as_published(tmp_path):
    """A run's first and last policy, the last one with CMA-ES's full lower-triangular factor (drawn as
    published, no longer cut to its diagonal): two PNGs. Their legends and titles are pinned in
    tests/test_trajectory_figures.py."""
    from rollout_worker.tasks import default_task

    task = default_task("car")
    mu, sigma = task.default_policy()
    first = record(0, 15.0, 0.6) | {"algorithm": "cmaes", "policy": {"mu": mu.tolist(), "factor": sigma.tolist(),
                                                                     "gain_names": list(task.gain_names)}}
    factor = np.tril(np.full((4, 4), 0.02)) + np.diag([0.05, 0.1, 0.1, 0.1])
    last = record(1, 5.0, 0.2) | {"algorithm": "cmaes", "policy": {"mu": [0.02, 1.5, 3.1, 4.6], "factor": factor.tolist(),
                                                                   "gain_names": list(task.gain_names)}}
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / ckpt.PROGRESS).write_text(json.dumps(first) + "\n" + json.dumps(last) + "\n")
    (run_dir / ckpt.CONFIG).write_text(json.dumps({"task_spec": task.spec}))
    paths = plot_trajectories(run_dir, tmp_path / "figs", 6)
    assert [p.name for p in paths] == ["trajectories_first.png", "trajectories_last.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in paths)


def test_the_evaluations_fig6_marks_vacuous_bounds_at_b_and_leaves_gaps():
    """One trial's bound of 36000 with b = 20 is drawn at b as a hollow marker, named vacuous; an
    undefined one (NaN) leaves a gap; the mean of the others is not swamped."""
    from types import SimpleNamespace

    import matplotlib.pyplot as plt

    from coordinator.evaluation.figures import convergence_figure

    ec = SimpleNamespace(task="car", trials=2, iterations=4, M=300, L=20, delta=0.05, algorithms=("reps",))
    bound = np.array([[10.0, 36000.0, 8.0, np.nan], [12.0, 9.0, 7.0, 6.0]])
    curves = {"reps": {"cost": bound * 0 + 5, "collision_rate": bound * 0 + 0.1, "bound_cost": bound,
                       "bound_collision": np.array([[0.5, 2.0, 0.3, 0.2], [0.4, 0.3, 0.3, 0.2]])}}
    fig = convergence_figure(ec, curves, b=20.0)
    try:
        ax_cost, ax_coll = fig.axes[2], fig.axes[3]
        marks = [line for line in ax_cost.get_lines() if "vacuous" in line.get_label()]
        assert len(marks) == 1 and list(marks[0].get_xdata()) == [1] and list(marks[0].get_ydata()) == [20.0]
        assert marks[0].get_markerfacecolor() == "none"
        mean = [line for line in ax_cost.get_lines() if line.get_label() == "REPS"][0].get_ydata()
        assert mean[1] == (20.0 + 9.0) / 2 and np.isnan(mean[3])  # clipped at b; a gap where undefined
        assert ax_cost.get_ylim()[1] <= 1.02 * 20.0 + 1e-9
        coll = [line for line in ax_coll.get_lines() if "vacuous" in line.get_label()]
        assert len(coll) == 1 and list(coll[0].get_ydata()) == [1.0]
    finally:
        plt.close(fig)
