"""The MuJoCo example plugin (examples/mujoco_reach), installed with pip and run end to end.

The package is installed at test time into a folder of its own (`pip install --no-deps
--no-build-isolation --target`, no network), so one process can have it (PYTHONPATH) and another
not. In process: the entry point finds it, its rows are bit-identical whatever the grouping, its
costs are bounded, a collision is MuJoCo's contact and costs b, and the conformance checker
passes it. End to end, on a real bus: a coordinator (embedded router) and a worker with the plugin
in separate processes tune it to a held-out certificate, and a worker without the plugin refuses
the run naming the command that installs it.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

from helpers import free_port

pytest.importorskip("mujoco", reason="the MuJoCo example needs mujoco (pip install mujoco)")

from rollout_worker import tasks  # noqa: E402
from rollout_worker.tasks import TaskSpecError, make_task, published_spec  # noqa: E402
from rollout_worker.worker import EXIT_SPEC_REFUSED  # noqa: E402

pytestmark = pytest.mark.timeout(300)

REPO = Path(__file__).resolve().parents[1]
SOURCE = REPO / "examples" / "mujoco_reach"
BIN = Path(sys.executable).parent
INSTALL_HINT = "pip install 'props-mujoco-reach==0.1.0'"
GOOD = np.array([5.0, 1.5, 1.0, 0.05])  # gains that avoid the spheres (README)
BLIND = np.array([8.0, 1.5, 0.0, 0.05])  # a firm reach without avoidance


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The plugin as pip installs it: its package and dist-info in a folder for sys.path/PYTHONPATH.
    Built from a copy of the source, so the build leaves nothing in the repository."""
    root = tmp_path_factory.mktemp("mujoco-plugin")
    src = root / "src"
    shutil.copytree(SOURCE, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    out = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index",
                          "--disable-pip-version-check", "--target", str(root / "site"), str(src)],
                         capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return root / "site"


@pytest.fixture
def plugin(site, monkeypatch):
    """The installed plugin importable in this process; the registry re-read before and after."""
    monkeypatch.syspath_prepend(str(site))
    tasks.registry_changed()
    yield site
    tasks.registry_changed()
    for name in [m for m in sys.modules if m.startswith("props_mujoco_reach")]:
        del sys.modules[name]


def seeds_for(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 2**64 - 1, n, dtype=np.uint64, endpoint=True)


# ---- in process --------------------------------------------------------------------------------------


def test_pip_installs_the_plugin_and_the_entry_point_names_its_distribution(plugin):
    entry = tasks.registry()["mujoco-reach"]
    assert (entry.distribution, entry.distribution_version, entry.target) == (
        "props-mujoco-reach", "0.1.0", "props_mujoco_reach.task:ReachTask")
    task = tasks.default_task("mujoco-reach")
    assert Path(sys.modules[type(task).__module__].__file__).is_relative_to(plugin)  # the installed copy
    spec = published_spec(task)
    assert spec["distribution"] == {"name": "props-mujoco-reach", "version": "0.1.0"}
    assert make_task(json.loads(json.dumps(spec))).params == task.params
    assert task.gain_names == ("kp", "kd", "krep", "rho") and task.cost_bound == 1.5 and task.n_steps == 400


def test_the_conformance_checker_passes_the_task(plugin):
    from rollout_worker.tasks.conformance import check_task

    report = check_task(tasks.default_task("mujoco-reach"), samples=16, time_budget_s=20.0)
    assert report.passed, "\n".join(f"{c.name}: {c.status}: {c.message}" for c in report.checks)


def test_rows_are_bit_identical_whatever_the_grouping_order_or_thread_count(plugin):
    task = tasks.default_task("mujoco-reach")
    mu, sigma = task.default_policy()
    rng = np.random.default_rng(1)
    gains = np.concatenate([mu + sigma * rng.standard_normal((8, 4)), GOOD + 0.2 * rng.standard_normal((7, 4))])
    seeds = seeds_for(15, 1)
    ref = task.simulate(gains, seeds)
    assert 0 < ref.collided.sum() < 15, "both outcomes in the batch"
    one = [task.simulate(gains[i:i + 1], seeds[i:i + 1]) for i in range(15)]
    groups = [task.simulate(gains[a:b], seeds[a:b]) for a, b in ((0, 1), (1, 3), (3, 15))]
    rev = task.simulate(gains[::-1], seeds[::-1])
    threaded = type(task)(task.params, nthread=2).simulate(gains, seeds)
    prepared = task.simulate(gains, seeds, prepared=task.prepare(seeds))
    with_traj = task.simulate(gains, seeds, trajectories=True)
    for other in ([np.concatenate([r.costs for r in one]), np.concatenate([r.collided for r in one])],
                  [np.concatenate([r.costs for r in groups]), np.concatenate([r.collided for r in groups])],
                  [rev.costs[::-1], rev.collided[::-1]], [threaded.costs, threaded.collided],
                  [prepared.costs, prepared.collided], [with_traj.costs, with_traj.collided]):
        assert np.array_equal(other[0], ref.costs) and np.array_equal(other[1], ref.collided)


def test_costs_stay_in_zero_b_for_any_gains_and_a_collision_costs_exactly_b(plugin):
    task = tasks.default_task("mujoco-reach")
    b = task.cost_bound
    wild = np.array([[0, 0, 0, 0], [1e9, 1e9, 1e9, 1e9], [-5, -1.5, -1, -0.05], [1e-9, 50, 0, 0.5],
                     [500, 0, 50, 1e-4], [3, 1e6, 1e6, 3]], dtype=np.float64)
    res = task.simulate(wild, seeds_for(6, 2))
    assert np.all(np.isfinite(res.costs)) and np.all((res.costs >= 0) & (res.costs <= b))
    assert np.all(res.costs[res.collided] == b)
    assert res.costs.dtype == np.float64 and res.collided.dtype == bool


def test_avoidance_gains_matter_a_blind_reach_collides_and_a_tuned_one_rarely(plugin):
    task = tasks.default_task("mujoco-reach")
    seeds = seeds_for(60, 3)
    blind = task.simulate(np.tile(BLIND, (60, 1)), seeds)
    good = task.simulate(np.tile(GOOD, (60, 1)), seeds)
    assert blind.collided.mean() >= 0.5, blind.collided.mean()
    assert good.collided.mean() <= 0.1, good.collided.mean()
    # Without a collision the blind reach gets there fast: its cost is the lowest one can pay.
    assert np.median(blind.costs[~blind.collided]) < np.median(good.costs[~good.collided])


def test_a_contact_mujoco_finds_ends_the_rollout_at_cost_b_and_pads_its_trajectory(plugin):
    from props_mujoco_reach.task import Scenes

    task = tasks.default_task("mujoco-reach")
    seeds = seeds_for(1, 4)
    s = task.prepare(seeds)
    # One sphere on the straight reach to the target, then none at all.
    mid = 0.5 * (s.target[0] + np.array([0.5 * np.cos(s.q_goal[0, 0]), 0.5 * np.sin(s.q_goal[0, 0])]))
    blocked = Scenes(s.q0, s.target, s.q_goal, np.zeros_like(s.obstacles), np.zeros_like(s.present))
    blocked.obstacles[0, 0], blocked.present[0, 0] = mid, True
    free = Scenes(s.q0, s.target, s.q_goal, s.obstacles, np.zeros_like(s.present))
    hit = task.simulate(BLIND[None], seeds, prepared=blocked, trajectories=True)
    clear = task.simulate(BLIND[None], seeds, prepared=free, trajectories=True)
    assert hit.collided[0] and hit.costs[0] == task.cost_bound
    traj = hit.trajectories[0]
    last = np.flatnonzero(np.any(traj != traj[-1], axis=1)).max() + 1  # where the padding starts
    assert 0 < last < task.n_steps and np.all(traj[last:] == traj[-1])
    # At the state of first contact the forearm is within touching distance of the sphere.
    hand, elbow = traj[last, :2], 0.5 * np.array([np.cos(traj[last, 2]), np.sin(traj[last, 2])])
    u = hand - elbow
    t = np.clip((mid - elbow) @ u / (u @ u), 0, 1)
    gap = np.linalg.norm(elbow + t * u - mid) - task.params.obstacle_radius - task.params.link_radius[1]
    assert gap < 0.01, gap
    # Without the sphere the same reach ends on the target.
    assert not clear.collided[0] and np.linalg.norm(clear.trajectories[0, -1, :2] - s.target[0]) < 0.03
    assert clear.costs[0] < 0.5


def test_a_spec_for_another_mujoco_release_is_refused_naming_the_one_to_install(plugin):
    spec = published_spec(tasks.default_task("mujoco-reach"))
    spec["params"]["mujoco_version"] = "3.1.0"
    with pytest.raises(TaskSpecError, match=r"mujoco 3\.1\.0, this host has mujoco .*pip install 'mujoco==3\.1\.0'"):
        make_task(spec)


# ---- end to end on a real bus --------------------------------------------------------------------------


def command(name: str) -> list[str]:
    script = BIN / name
    if script.exists():
        return [str(script)]
    return [sys.executable, "-m", {"props-coord": "coordinator.cli", "props-worker": "rollout_worker.cli"}[name]]


def env_with(site: Path | None) -> dict:
    """This environment, with the plugin on PYTHONPATH (site) or certainly not (None)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    if site is not None:
        env["PYTHONPATH"] = str(site)
    return env


def stop(proc: subprocess.Popen) -> None:
    """Teardown: the process group a test started (start_new_session), by its id."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait(10)


@pytest.mark.slow
def test_a_run_on_the_plugin_ends_with_a_certificate_and_a_worker_without_it_says_what_to_install(site, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_id = "mjr-" + uuid.uuid4().hex[:8]
    run_dir = tmp_path / "run"
    started: list[subprocess.Popen] = []
    logs = []

    def launch(name: str, args: list[str], plugin_site: Path | None, log: str) -> subprocess.Popen:
        logs.extend([open(tmp_path / f"{log}.out", "w"), open(tmp_path / f"{log}.err", "w")])  # noqa: SIM115 (closed below)
        proc = subprocess.Popen(command(name) + args, cwd=tmp_path, env=env_with(plugin_site), stdout=logs[-2],
                                stderr=logs[-1], start_new_session=True)
        started.append(proc)
        return proc

    def read(log: str) -> str:
        return (tmp_path / f"{log}.out").read_text() + (tmp_path / f"{log}.err").read_text()

    try:
        coord = launch("props-coord", ["start", "--task", "mujoco-reach", "-M", "30", "-L", "2", "--max-iterations", "2",
                                       "--certify-samples", "60", "--local-workers", "0", "--listen", endpoint,
                                       "--run-id", run_id, "--run-dir", str(run_dir), "--no-display"], site, "coord")
        # First the worker without the plugin, alone on the run: it refuses the spec until its
        # refusal has lasted its grace period, then exits with the install command.
        lacking = launch("props-worker", ["--connect", endpoint, "--run", run_id, "--id", "lacking"], None, "lacking")
        try:
            rc = lacking.wait(90)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"the worker without the plugin kept running:\n{read('lacking')[-3000:]}") from None
        lacking_err = (tmp_path / "lacking.err").read_text()
        assert rc == EXIT_SPEC_REFUSED, read("lacking")[-3000:]
        assert INSTALL_HINT in lacking_err and "mujoco-reach" in lacking_err, lacking_err[-3000:]
        assert coord.poll() is None, read("coord")[-3000:]
        # Then the worker with it: the run trains, certifies, and the coordinator exits.
        worker = launch("props-worker", ["--connect", endpoint, "--run", run_id, "--id", "mj", "--exit-when-done"], site, "worker")
        try:
            assert coord.wait(180) == 0, read("coord")[-3000:]
            assert worker.wait(60) == 0, read("worker")[-3000:]
        except subprocess.TimeoutExpired:
            raise AssertionError(f"the run did not finish:\n{read('coord')[-3000:]}\n{read('worker')[-3000:]}") from None
    finally:
        for proc in started:
            stop(proc)
        for f in logs:
            f.close()

    progress = [json.loads(x) for x in (run_dir / "progress.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in progress] == [0, 1] and all(r["task"] == "mujoco-reach" for r in progress)
    config = json.loads((run_dir / "config.json").read_text())
    assert config["task_spec"]["name"] == "mujoco-reach" and config["task_spec"]["params"]["mujoco_version"]
    cert = json.loads((run_dir / "certificate.json").read_text())
    assert cert["held_out"] is True and {t["target"] for t in cert["targets"]} == {"policy", "controller"}
    for target in cert["targets"]:
        assert target["K"] == 60 and target["b"] == 1.5 and target["gain_names"] == ["kp", "kd", "krep", "rho"]
        assert 0 <= target["cost_mean"] <= target["cost_bound"] and 0 <= target["collision_rate"] <= target["collision_bound"] <= 1
    assert "certificate (controller): claim 1, held-out, 60 rollouts" in read("coord")
