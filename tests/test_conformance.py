"""The task conformance checker (rollout_worker/tasks/conformance.py, `props-coord check-task`): the
built-in tasks and docs/tasks.md's example pass it, and each deliberately broken task fails the
check named for what it breaks, with a message that says how to fix it."""
from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
import time
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from coordinator.cli import app
from rollout_worker.tasks import SimResult, Task, TaskSpecError, default_task, task_names
from rollout_worker.tasks.car import CarTask
from rollout_worker.tasks.conformance import CHECKS, FAIL, PASS, SKIP, check_task
from rollout_worker.tasks.quadratic import QuadraticTask
from rollout_worker.tasks.quadrotor import QuadrotorTask

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


# -- a small correct task, and broken variants of it ------------------------------------------------
@dataclass(frozen=True)
class ToyParams:
    bound: float = 10.0
    scale: float = 1.0
    radius: float = 1.5  # |gain 0| beyond this collides


class ToyTask(Task):
    """cost = scale |xi|^2 + 0.1 noise(seed), saturated at b; |xi_0| > radius collides."""

    name = "toy"
    version = 1
    gain_names = ("a", "b")
    Params = ToyParams

    @property
    def cost_bound(self):
        return self.params.bound

    @property
    def n_steps(self):
        return 1

    def default_policy(self):
        return np.zeros(2), np.ones(2)

    def noise(self, seeds):
        return np.array([np.random.default_rng(int(s)).standard_normal() for s in seeds])

    def raw(self, gains, seeds, noise=None):
        noise = self.noise(seeds) if noise is None else noise
        return self.params.scale * np.sum(gains * gains, axis=1) + 0.1 * noise, np.abs(gains[:, 0]) > self.params.radius

    def finish(self, raw, collided):
        b = self.params.bound
        return SimResult(costs=np.where(collided | ~np.isfinite(raw), b, np.clip(raw, 0.0, b)), collided=collided)

    def simulate(self, gains, seeds, *, trajectories=False, prepared=None):
        gains, seeds = self.check_inputs(gains, seeds)
        return self.finish(*self.raw(gains, seeds, prepared))

    def prepare(self, seeds):
        return self.noise(seeds)


class UnseededTask(ToyTask):
    """Draws its noise from numpy's global generator: not a function of the seeds."""

    def noise(self, seeds):
        return np.random.standard_normal(len(seeds))


class AboveBoundTask(ToyTask):
    """Forgets to saturate: costs above b."""

    def finish(self, raw, collided):
        return SimResult(costs=np.where(collided, self.params.bound, np.maximum(5.0 * raw, 0.0)), collided=collided)


class CollisionBelowBTask(ToyTask):
    """Saturates at b but lets a collided rollout keep its (lower) cost."""

    def finish(self, raw, collided):
        return SimResult(costs=np.clip(raw, 0.0, self.params.bound), collided=collided)


class NeighbourTask(ToyTask):
    """Normalises by a batch statistic: a row's cost depends on the rows beside it."""

    def raw(self, gains, seeds, noise=None):
        raw, collided = super().raw(gains, seeds, noise)
        return raw + 0.01 * np.mean(raw), collided


class ForgetfulSpecTask(ToyTask):
    """from_spec ignores the spec: the task a worker builds is not the one published."""

    @classmethod
    def from_spec(cls, spec):
        return cls()


class HiddenStateTask(ToyTask):
    """A constructor argument outside Params: the spec round-trips, the simulation does not."""

    def __init__(self, params=None, gain_scale: float = 1.0):
        super().__init__(params)
        self.gain_scale = gain_scale

    def raw(self, gains, seeds, noise=None):
        raw, collided = super().raw(gains, seeds, noise)
        return self.gain_scale * raw, collided


class PrepareMismatchTask(ToyTask):
    """prepare draws the noise from another stream than simulate does."""

    def prepare(self, seeds):
        return np.array([np.random.default_rng([int(s), 1]).standard_normal() for s in seeds])


class InPlaceTask(ToyTask):
    """Takes |gains| in place: the gains it was given are not those it returns to the worker."""

    def simulate(self, gains, seeds, *, trajectories=False, prepared=None):
        np.abs(gains, out=gains)
        return super().simulate(gains, seeds, prepared=prepared)


class SlowTask(ToyTask):
    """Correct, 1 ms per rollout."""

    def simulate(self, gains, seeds, *, trajectories=False, prepared=None):
        time.sleep(1e-3 * len(seeds))
        return super().simulate(gains, seeds, prepared=prepared)


def failed(report) -> set[str]:
    return {c.name for c in report.checks if c.status == FAIL}


# -- the built-ins and the documentation's example pass -----------------------------------------------
@pytest.mark.parametrize("cls", [CarTask, QuadrotorTask, QuadraticTask], ids=lambda c: c.name)
def test_builtin_tasks_pass_every_check_within_seconds(cls):
    t0 = time.perf_counter()
    report = check_task(cls())
    assert report.passed, report.text()
    assert [c.name for c in report.checks] == list(CHECKS) and all(c.status == PASS for c in report.checks)
    assert report.rows == report.samples == 64
    assert report.speed.rollouts_per_s > 0 and report.speed.steps_per_s == pytest.approx(report.speed.rollouts_per_s * cls().n_steps)
    assert time.perf_counter() - t0 < 20  # a few seconds on a shared core; it is ~1 s alone


@pytest.mark.parametrize("name", sorted(set(task_names()) - {"car", "quadrotor", "quadratic"}))
def test_every_other_registered_task_passes(name):
    """Tasks registered beside the three (cartpole, with its optional dependency installed)."""
    try:
        task = default_task(name)
    except TaskSpecError as e:  # an optional dependency missing on this host
        pytest.skip(str(e))
    report = check_task(task, samples=32)
    assert report.passed, report.text()


def doc_example() -> str:
    """The one python block of docs/tasks.md's section "A complete minimal task"."""
    text = (ROOT / "docs" / "tasks.md").read_text()
    section = re.search(r"^## A complete minimal task\n(.*?)(?=^## )", text, re.S | re.M)
    assert section, "docs/tasks.md lost its section '## A complete minimal task'"
    blocks = re.findall(r"^```python\n(.*?)^```", section.group(1), re.S | re.M)
    assert len(blocks) == 1
    return blocks[0]


def test_the_documented_example_task_passes(monkeypatch):
    module = types.ModuleType("my_point_task_doc")
    monkeypatch.setitem(sys.modules, module.__name__, module)  # dataclasses and type hints look it up
    exec(compile(doc_example(), "docs/tasks.md", "exec"), module.__dict__)
    report = check_task(module.PointTask(), samples=32)
    assert report.passed, report.text()
    assert module.PointTask.from_spec(module.PointTask().spec).params == module.PointParams()


def test_toy_reference_passes():
    report = check_task(ToyTask(ToyParams(scale=2.0)), samples=32)
    assert report.passed, report.text()


# -- broken tasks fail the check named for what they break --------------------------------------------
def test_unseeded_randomness_fails_determinism_on_a_plain_repeat():
    report = check_task(UnseededTask(), samples=32)
    assert failed(report) == {"determinism"}, report.text()
    message = report["determinism"].message
    assert "the same batch simulated again gives other results" in message and "default_rng(int(seeds[b]))" in message
    for name in ("spec", "row_independence", "prepare", "trajectories"):  # nothing more to learn until it repeats
        assert report[name].status == SKIP and "(see determinism)" in report[name].message


def test_a_cost_above_b_fails_bounds_only():
    report = check_task(AboveBoundTask(), samples=32)
    assert failed(report) == {"bounds"}, report.text()
    assert "above b = 10" in report["bounds"].message and "np.clip(costs, 0, b)" in report["bounds"].message


def test_a_collision_below_b_fails_collisions_only():
    report = check_task(CollisionBelowBTask(), samples=32)
    assert failed(report) == {"collisions"}, report.text()
    assert "cost other than b = 10" in report["collisions"].message and "np.where(collided, b, costs)" in report["collisions"].message


def test_rows_that_depend_on_their_neighbours_fail_determinism_and_row_independence():
    report = check_task(NeighbourTask(), samples=32)
    assert failed(report) == {"determinism", "row_independence"}, report.text()
    assert "again" not in report["determinism"].message  # repeatable, just not row-wise
    assert "one row per call" in report["determinism"].message and "in groups of 1 + 2 + rest" in report["determinism"].message
    assert "(gains[b], seeds[b]) only" in report["row_independence"].message


def test_a_spec_that_does_not_round_trip_fails_spec_only():
    report = check_task(ForgetfulSpecTask(ToyParams(scale=2.0)), samples=32)
    assert failed(report) == {"spec"}, report.text()
    assert "does not round-trip" in report["spec"].message and "scale" in report["spec"].message


def test_state_outside_the_spec_fails_spec_only():
    report = check_task(HiddenStateTask(gain_scale=3.0), samples=32)
    assert failed(report) == {"spec"}, report.text()
    assert "rebuilt from the spec simulates differently" in report["spec"].message


def test_a_prepare_that_differs_from_simulate_fails_prepare_only():
    report = check_task(PrepareMismatchTask(), samples=32)
    assert failed(report) == {"prepare"}, report.text()


def test_gains_changed_in_place_fail_outputs_and_skip_what_builds_on_it():
    report = check_task(InPlaceTask(), samples=32)
    assert report["outputs"].status == FAIL and "in place" in report["outputs"].message
    for name in ("bounds", "collisions", "determinism", "row_independence", "prepare", "trajectories", "speed"):
        assert report[name].status == SKIP and "outputs failed" in report[name].message
    assert report.speed is not None  # it was measured before the verdict


def test_bad_declarations_fail_attributes_and_default_policy():
    class Bad(ToyTask):
        name = "has space"
        version = "1"
        gain_names = ("a", "a")
        default_bound_threshold = 20.0  # above b = 10

        def default_policy(self):
            return np.zeros(3), -np.ones(3)

    report = check_task(Bad(), samples=8)
    msg = report["attributes"].message
    assert report["attributes"].status == FAIL
    for part in ("name must be", "version must be an int", "gain_names must be unique", "default_bound_threshold"):
        assert part in msg
    assert report["default_policy"].status == SKIP  # the gain count is unknown
    assert not report.passed


def test_an_exception_in_simulate_is_a_failed_check_naming_the_line():
    class Raising(ToyTask):
        def simulate(self, gains, seeds, *, trajectories=False, prepared=None):
            np.random.seed(int(seeds[-1]))  # a 32-bit seed API: 2**64 - 1 does not fit
            return super().simulate(gains, seeds)

    report = check_task(Raising(), samples=8)
    msg = report["outputs"].message
    assert report["outputs"].status == FAIL and "ValueError" in msg and "test_conformance.py:" in msg and "2**64" in msg


def test_a_slow_task_is_checked_on_fewer_rows_within_the_budget_and_speed_can_fail():
    t0 = time.perf_counter()
    report = check_task(SlowTask(), samples=64, time_budget_s=0.3, max_rollout_s=1e-4)
    assert time.perf_counter() - t0 < 3
    assert 4 <= report.rows < 64 and "time budget" in report["determinism"].message
    assert failed(report) == {"speed"}, report.text()
    assert "first lease" in report["speed"].message
    assert 500 < report.speed.rollouts_per_s < 1100


def test_samples_below_four_are_refused():
    with pytest.raises(ValueError, match="samples"):
        check_task(ToyTask(), samples=3)


# -- props-coord check-task ------------------------------------------------------------------------
def test_cli_passes_the_quadratic_task():
    r = runner.invoke(app, ["check-task", "quadratic", "--samples", "16"])
    assert r.exit_code == 0, r.output
    assert "all 11 checks pass" in r.output and "PASS  determinism" in r.output


def test_cli_refuses_an_unknown_task_with_exit_2():
    r = runner.invoke(app, ["check-task", "no-such-task"])
    assert r.exit_code == 2
    assert "no-such-task" in r.output and "quadratic" in r.output  # what is installed instead


def test_cli_fails_a_broken_plugin_found_through_its_entry_point(tmp_path):
    """A plugin distribution on sys.path (a dist-info with a props.tasks entry point, as pip installs
    one) whose costs exceed b: found by name, checked, exit 1 naming the failed check."""
    (tmp_path / "broken_plugin.py").write_text(textwrap.dedent("""
        from dataclasses import dataclass

        import numpy as np

        from rollout_worker.tasks import SimResult, Task


        @dataclass(frozen=True)
        class BrokenParams:
            bound: float = 10.0


        class BrokenCost(Task):
            name = "broken-cost"
            version = 1
            gain_names = ("a",)
            Params = BrokenParams
            cost_bound = property(lambda self: self.params.bound)
            n_steps = property(lambda self: 1)

            def default_policy(self):
                return np.zeros(1), np.ones(1)

            def simulate(self, gains, seeds, *, trajectories=False, prepared=None):
                gains, seeds = self.check_inputs(gains, seeds)
                return SimResult(costs=self.params.bound + gains[:, 0] ** 2, collided=np.zeros(len(seeds), bool))
    """))
    info = tmp_path / "broken_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[props.tasks]\nbroken-cost = broken_plugin:BrokenCost\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)])}
    r = subprocess.run([sys.executable, "-m", "coordinator.cli", "check-task", "broken-cost", "--samples", "8"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r.stdout + r.stderr
    assert re.search(r"FAIL\s+bounds\s+.*above b = 10", r.stdout), r.stdout
    assert "1 of 11 checks failed: bounds (the contract: docs/tasks.md)" in r.stdout
