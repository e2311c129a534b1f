"""The paper's evaluation as one command: T training trials of every algorithm, each final policy run
on K common test contexts, then Tables I and II, the bound's record and the figures (section IV-B).

    props-coord evaluate --task car                      # T = 10, K = 1000, 100 iterations, M = 300, L = 20

Every run is an ordinary coordinator run on one bus (coordinator.campaign): one embedded router and
local workers (or --connect routers and their workers), run ids <eval id>-<alg>-t<t>[-test].

Seeds (common random numbers):
- training trial t of EVERY algorithm uses the seed root `seed + t`: sample j of iteration i draws
  the same context and the same normal vector z for all algorithms (the gains mu + sigma z differ
  because the policies do). "In a single trial, each algorithm is given the same samples".
- the evaluation of every final policy uses the seed root `seed + EVAL_SEED_OFFSET`: a run of the
  "fixed" algorithm (props/algorithms/fixed.py) with M = K for one iteration, so every policy meets
  the same K contexts and the same z_k; the per-sample costs are its final_batch.npz, paired by
  sample index across algorithms (Table I's matched pairs).
- bench/tune_baselines.py tunes on the seed roots `TUNE_SEED_OFFSET + s`, disjoint from both.
Training runs always do `max_iterations` batches (no bound threshold), so convergence curves align.
The final policy of a run is the one that drew its last batch.

Layout of the evaluation directory:
    evaluation.json         settings, seeds, hyperparameters, eval id, wall time of each invocation
    runs/<alg>-t<t>/        training run (a props-coord run directory)
    runs/<alg>-t<t>-test/   its evaluation run (fixed policy, K samples)
    test_costs.npz          costs (A, T, K), collided (A, T, K), algorithms
    results.json            every statistic of report.md
    figures/*.png, report.md
Resumable: run it again with the same --eval-dir; completed runs are skipped, an interrupted one
resumes from its checkpoint (coordinator.campaign), and the settings must match the saved ones.
"""
from __future__ import annotations

import dataclasses
import datetime
import json
import logging
import math
import os
import platform
import secrets
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from props.algorithms import ALGORITHM_NAMES, config_class
from protocol.records import _clean

from .. import checkpoint as ckpt
from ..config import ConfigError, RunConfig, load_toml
from . import stats as st
from .campaign import BusConfig, Campaign, run_done
from .paths import test_dir, train_dir

log = logging.getLogger("props.evaluate")

EVAL_SEED_OFFSET = 1_000_000
TUNE_SEED_OFFSET = 500_000
# No bound reaches this (J+ >= 2 sqrt(log(1/delta) ...) > 0): training runs do exactly `max_iterations` batches.
NEVER = 1e-300
SCHEMA = "props.evaluation/1"
EVALUATION = "evaluation.json"
DEFAULT_HYPERPARAMETERS = Path(__file__).with_name("tuned_hyperparameters.toml")
DEFAULT_SOURCE = "coordinator/evaluation/tuned_hyperparameters.toml (shipped default)"
# Settings of the whole evaluation; a hyperparameter table may not set them.
RESERVED = ("M", "L", "delta")


class EvalError(ValueError):
    """An evaluation that cannot be run as asked; the message says why and what to do."""


@dataclass(frozen=True)
class EvalConfig:
    task: str = "car"  # car | quadrotor | quadratic | cartpole | a plugin's
    trials: int = 10  # training trials T per algorithm (paper: 10)
    test_contexts: int = 1000  # K test contexts each final policy is run on (paper: 1000)
    algorithms: tuple[str, ...] = ALGORITHM_NAMES  # the first is the reference of Table I
    max_iterations: int = 100  # batches per training run, exactly: no bound threshold (the paper's figures: 100)
    M: int = 300  # samples per batch (paper: 300)
    L: int = 20  # replay length (paper: 20)
    delta: float = 0.05  # confidence (paper: 0.05)
    seed: int = 0  # trial t trains on seed root seed + t; the test contexts use seed + EVAL_SEED_OFFSET
    task_params: dict = field(default_factory=dict)  # overrides of the task's parameters
    hyperparameters: dict = field(default_factory=dict)  # {algorithm: {key: value}} for this task
    hyperparameters_source: str = ""  # the TOML file they came from
    eval_id: str = ""  # prefix of every run id of this evaluation ('' : generated)

    def __post_init__(self) -> None:
        def bad(name, why):
            raise EvalError(f"setting '{name}': {why}")

        from rollout_worker.tasks import TaskSpecError, task_class

        try:
            task_class(self.task)
        except TaskSpecError as e:
            bad("task", str(e))
        for name, low in (("trials", 1), ("test_contexts", 2), ("max_iterations", 1), ("M", 2), ("L", 1)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < low:
                bad(name, f"must be an integer >= {low}, got {v!r}")
        algs = tuple(self.algorithms)
        unknown = [a for a in algs if a not in ALGORITHM_NAMES]
        if unknown or not algs or len(set(algs)) != len(algs):
            bad("algorithms", f"a comma list of distinct names from {list(ALGORITHM_NAMES)}, got {list(algs)}")
        object.__setattr__(self, "algorithms", algs)
        if "pgpe" in algs and self.M % 2:
            bad("M", f"PGPE draws symmetric pairs: M must be even, got {self.M}")
        if not 0 < self.delta < 1:
            bad("delta", f"must be in (0, 1), got {self.delta!r}")
        if not isinstance(self.seed, int) or not 0 <= self.seed < 2**62:
            bad("seed", f"must be an integer in [0, 2^62), got {self.seed!r}")
        extra = sorted(set(self.hyperparameters) - set(ALGORITHM_NAMES))
        if extra:
            bad("hyperparameters", f"unknown algorithm(s) {extra}")
        # Only the tables of the algorithms evaluated (a shared file has every algorithm's).
        object.__setattr__(self, "hyperparameters", {a: dict(self.hyperparameters[a]) for a in algs if a in self.hyperparameters})

    # seeds and runs ------------------------------------------------------------------------------
    def train_seed(self, trial: int) -> int:
        return self.seed + trial

    @property
    def eval_seed(self) -> int:
        return self.seed + EVAL_SEED_OFFSET

    @property
    def reference(self) -> str:
        return self.algorithms[0]

    @property
    def iterations(self) -> int:
        """Batches per training run (max_iterations; the name of evaluation.json before it was renamed)."""
        return self.max_iterations

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["algorithms"] = list(self.algorithms)
        return d

    @classmethod
    def from_dict(cls, values: dict) -> "EvalConfig":
        values = _renamed(values)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise EvalError(f"unknown evaluation setting(s) {unknown}; known: {sorted(names)}")
        if "algorithms" in values:
            values["algorithms"] = tuple(values["algorithms"])
        return cls(**values)

    @classmethod
    def from_sources(cls, options: dict, *, hyperparameters_file: str | Path | None = None, saved: dict | None = None,
                     where: str | Path = "") -> "EvalConfig":
        """The evaluation's settings from its sources: defaults < the command line (options; None:
        not given; algorithms may be a comma list) for a new evaluation, or the saved settings of
        the one in `where` (its evaluation.json 'config'), which the given ones must agree with.

        The hyperparameters: options['hyperparameters'] if given, else read from
        hyperparameters_file (--hyperparameters), else for a new evaluation the shipped tuned values;
        a continued evaluation keeps its own. Where they were read from does not matter, only their values.
        """
        given = _renamed({k: v for k, v in options.items() if v is not None})
        if isinstance(given.get("algorithms"), str):
            given["algorithms"] = tuple(a.strip() for a in given["algorithms"].split(",") if a.strip())
            if not given["algorithms"]:
                del given["algorithms"]
        base = _renamed(saved) if saved is not None else {}
        if "hyperparameters" not in given and (hyperparameters_file is not None or saved is None):
            source = hyperparameters_file or DEFAULT_HYPERPARAMETERS
            task, M = given.get("task") or base.get("task") or "car", given.get("M") or base.get("M") or 300
            given["hyperparameters"] = load_hyperparameters(source, task, M)
            given["hyperparameters_source"] = str(source) if hyperparameters_file is not None else DEFAULT_SOURCE
        if saved is None:
            return cls.from_dict(given)
        ec = cls.from_dict(base)
        current = ec.to_dict()
        differ = [k for k, v in cls.from_dict({**base, **given}).to_dict().items() if v != current[k] and k != "hyperparameters_source"]
        if differ:
            raise EvalError(
                f"{where} holds an evaluation with other settings ({', '.join(f'{k}={current[k]!r}' for k in differ)}); "
                "run it again without those options to continue it, or choose another --eval-dir"
            )
        return ec


def _renamed(values: dict) -> dict:
    """Settings with their names of today: 'iterations' is max_iterations (evaluation.json before the rename)."""
    values = dict(values)
    if "iterations" in values:
        legacy = values.pop("iterations")
        values.setdefault("max_iterations", legacy)
    return values


def load_hyperparameters(path: str | Path, task: str, M: int = 300) -> dict:
    """{algorithm: {key: value}} for `task` from a TOML file of tables [<alg>] (every task) and
    [<task>.<alg>] (that task; wins key by key). Each table is checked against the algorithm's
    config (unknown or mistyped keys are refused by name); M, L and delta are the evaluation's."""
    from rollout_worker.tasks import task_names

    tasks = set(task_names()) | {task}
    p = Path(path)
    try:
        data = load_toml(p, "--hyperparameters")
    except ConfigError as e:
        raise EvalError(str(e)) from None
    out: dict[str, dict] = {}
    for key, table in data.items():
        if key in ALGORITHM_NAMES:
            if not isinstance(table, dict):
                raise EvalError(f"{p}: [{key}] must be a table")
            out.setdefault(key, {})
            out[key] = {**table, **out[key]}  # a task table read earlier still wins
        elif key in tasks:
            if key != task:
                continue
            for alg, sub in table.items():
                if alg not in ALGORITHM_NAMES or not isinstance(sub, dict):
                    raise EvalError(f"{p}: [{key}.{alg}] is not a table of an algorithm of {list(ALGORITHM_NAMES)}")
                out[alg] = {**out.get(alg, {}), **sub}
        else:
            raise EvalError(f"{p}: unknown table [{key}]; use [<algorithm>] or [<task>.<algorithm>] "
                            f"with algorithms {list(ALGORITHM_NAMES)} and tasks {sorted(tasks)}")
    for alg, table in out.items():
        reserved = sorted(set(table) & set(RESERVED))
        if reserved:
            raise EvalError(f"{p}: [{alg}] sets {reserved}; those are the evaluation's (-M, -L, --delta)")
        try:
            config_class(alg).from_dict({**table, "M": M})
        except ValueError as e:
            raise EvalError(f"{p}: [{alg}]: {e}") from None
    return {alg: out[alg] for alg in sorted(out)}


# ---- the runs ----------------------------------------------------------------------------------






def training_config(ec: EvalConfig, eval_dir: Path, alg: str, trial: int) -> RunConfig:
    return RunConfig(
        task=ec.task, task_params=dict(ec.task_params), algorithm=alg, algorithm_config=dict(ec.hyperparameters.get(alg, {})),
        M=ec.M, L=ec.L, delta=ec.delta, seed=ec.train_seed(trial), bound_threshold=NEVER, max_iterations=ec.max_iterations,
        run_id=f"{ec.eval_id}-{alg}-t{trial}", run_dir=str(train_dir(eval_dir, alg, trial)),
    )


def test_config(ec: EvalConfig, eval_dir: Path, alg: str, trial: int, final: dict) -> RunConfig:
    """The evaluation run of a final policy: fixed policy, K samples, one iteration, the common
    evaluation seed. L = 1: its bound is on that batch alone (an honest certificate: the policy was
    fixed before the batch was drawn)."""
    return RunConfig(
        task=ec.task, task_params=dict(ec.task_params), algorithm="fixed",
        algorithm_config={"mu": list(final["mu"]), "factor": final["factor"]},
        M=ec.test_contexts, L=1, delta=ec.delta, seed=ec.eval_seed, bound_threshold=NEVER, max_iterations=1,
        certify_samples=0,  # this run is itself the test of a fixed policy; its training run certified it
        run_id=f"{ec.eval_id}-{alg}-t{trial}-test", run_dir=str(test_dir(eval_dir, alg, trial)),
    )


def prepare(eval_dir: Path, requested: dict, hyperparameters_file: str | Path | None = None) -> EvalConfig:
    """The evaluation of `eval_dir`: the saved one (the requested settings must agree with it), or
    a new one from the requested settings (written to evaluation.json). EvalConfig.from_sources
    says how the sources merge."""
    eval_dir = Path(eval_dir)
    path = eval_dir / EVALUATION
    saved = None
    if path.is_file():
        saved = ckpt.read_json(path)
        if saved.get("schema") != SCHEMA:
            raise EvalError(f"{path}: not an evaluation of this version (schema {saved.get('schema')!r})")
        saved = saved["config"]
    ec = EvalConfig.from_sources(requested, hyperparameters_file=hyperparameters_file, saved=saved, where=eval_dir)
    if saved is not None:
        return ec
    if not ec.eval_id:
        ec = dataclasses.replace(ec, eval_id="ev" + secrets.token_hex(3))
    eval_dir.mkdir(parents=True, exist_ok=True)
    ckpt.write_json(path, {"schema": SCHEMA, "config": ec.to_dict(), "train_seeds": [ec.train_seed(t) for t in range(ec.trials)],
                           "eval_seed": ec.eval_seed, "sessions": []})
    return ec


def _record_session(eval_dir: Path, session: dict) -> None:
    path = Path(eval_dir) / EVALUATION
    saved = ckpt.read_json(path)
    saved.setdefault("sessions", []).append(session)
    ckpt.write_json(path, _clean(saved))


def machine() -> dict:
    return {"host": platform.node(), "cpus": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "python": platform.python_version()}


def run_plan(ec: EvalConfig) -> list[tuple[str, str, int]]:
    """(kind, algorithm, trial) in execution order: trial by trial, each algorithm trained then tested,
    so an interrupted evaluation has whole trials to show."""
    return [(kind, alg, t) for t in range(ec.trials) for alg in ec.algorithms for kind in ("train", "test")]


def evaluate(
    ec: EvalConfig,
    eval_dir: Path,
    bus_config: BusConfig,
    *,
    stop: threading.Event | None = None,
    on_run: Callable[[int, int, str, str], None] | None = None,
    on_progress: Callable[[dict], None] | None = None,
    analyze_after: bool = True,
) -> dict:
    """Run (or continue) the evaluation; returns {"complete", "computed", "skipped", "results"}.

    on_run(done, total, label, state): before each run (state 'done' | 'partial' | 'stale' | 'new').
    """
    from .campaign import run_state

    eval_dir = Path(eval_dir)
    stop = stop or threading.Event()
    plan = run_plan(ec)
    t0, started = time.monotonic(), datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    computed = skipped = 0
    complete = False
    finals: dict[tuple[str, int], dict] = {}
    try:
        with Campaign(bus_config, prefix=ec.eval_id, stop=stop) as campaign:
            for done, (kind, alg, t) in enumerate(plan):
                if stop.is_set():
                    break
                cfg = training_config(ec, eval_dir, alg, t) if kind == "train" else test_config(ec, eval_dir, alg, t, finals[(alg, t)])
                state = run_state(Path(cfg.run_dir))
                if on_run is not None:
                    on_run(done, len(plan), f"{alg} trial {t} {'training' if kind == 'train' else 'test'}", state)
                final = campaign.run(cfg, on_progress)
                if final is None:
                    break
                computed += state != "done"
                skipped += state == "done"
                if kind == "train":
                    finals[(alg, t)] = final
            else:
                complete = True
                if on_run is not None:
                    on_run(len(plan), len(plan), "done", "done")
    finally:
        _record_session(eval_dir, {"started": started, "wall_s": time.monotonic() - t0, "runs_computed": computed,
                                   "runs_skipped": skipped, "complete": complete, "machine": machine(),
                                   "bus": {"listen": list(bus_config.listen), "connect": list(bus_config.connect),
                                           "local_workers": bus_config.local_workers}})
    results = analyze(eval_dir) if complete and analyze_after else None
    return {"complete": complete, "computed": computed, "skipped": skipped, "results": results}


# ---- analysis ----------------------------------------------------------------------------------


def load_test_costs(ec: EvalConfig, eval_dir: Path) -> tuple[dict, dict]:
    """({alg: (T, K) costs}, {alg: (T, K) collided}) from every test run's final_batch.npz."""
    costs, collided = {}, {}
    for alg in ec.algorithms:
        cs, ks = [], []
        for t in range(ec.trials):
            d = test_dir(eval_dir, alg, t)
            if not run_done(d):
                raise EvalError(f"{d} is not complete; run the evaluation to its end first")
            with np.load(d / ckpt.FINAL_BATCH) as z:
                cs.append(z["costs"])
                ks.append(z["collided"].astype(bool))
        costs[alg], collided[alg] = np.stack(cs), np.stack(ks)
    return costs, collided


def analyze(eval_dir: Path, figures: bool = True) -> dict:
    """Statistics, figures and report.md of a complete evaluation directory."""
    from . import figures as figs

    eval_dir = Path(eval_dir)
    saved = ckpt.read_json(eval_dir / EVALUATION)
    ec = EvalConfig.from_dict(saved["config"])
    costs, collided = load_test_costs(ec, eval_dir)
    ckpt.save_arrays(eval_dir / "test_costs.npz", costs=np.stack([costs[a] for a in ec.algorithms]),
                     collided=np.stack([collided[a] for a in ec.algorithms]), algorithms=np.array(ec.algorithms))
    training = {alg: [ckpt.read_progress(train_dir(eval_dir, alg, t)) for t in range(ec.trials)] for alg in ec.algorithms}
    curves = {alg: st.convergence(training[alg], ec.max_iterations) for alg in ec.algorithms}

    per_alg = {}
    for alg in ec.algorithms:
        test_records = [ckpt.read_progress(test_dir(eval_dir, alg, t))[-1] for t in range(ec.trials)]
        last = curves[alg]
        per_alg[alg] = {
            "test_cost_mean": float(costs[alg].mean()),
            "test_cost_per_trial": costs[alg].mean(axis=1).tolist(),
            "test_collision_per_trial": collided[alg].mean(axis=1).tolist(),
            # The certificate of the fixed final policy on the K test samples (delta/2 each, jointly).
            "test_bound_cost": [r["bound"]["cost"] for r in test_records],
            "test_bound_collision": [r["bound"]["collision"] for r in test_records],
            "final_train_cost": last["cost"][:, -1].tolist(),
            "final_bound_cost": last["bound_cost"][:, -1].tolist(),
            "final_bound_collision": last["bound_collision"][:, -1].tolist(),
            "bound_undefined_fraction": float(np.mean(np.isnan(last["bound_cost"]))),
            "train_wall_s": [float(recs[-1]["elapsed_s"]) if recs else None for recs in training[alg]],
            "exceedance": st.bound_exceedance(training[alg]) if any(r.get("predicted_bound") is not None for recs in training[alg] for r in recs) else None,
            # The bound predicted for the final policy against its mean cost on the K test contexts
            # (a far more precise estimate of its expected cost than one batch of M).
            "final_predicted_bound": last["predicted_bound"][:, -1].tolist(),
            # Each training run's held-out certificate (certificate.json): {target: [claim per trial]}.
            "certified": held_out_certificates(eval_dir, alg, ec.trials),
        }
    results = {
        "schema": "props.evaluation-results/1",
        "config": ec.to_dict(),
        "train_seeds": [ec.train_seed(t) for t in range(ec.trials)],
        "eval_seed": ec.eval_seed,
        "reference": ec.reference,
        "b": float(training[ec.reference][0][0]["b"]),  # the task's declared cost bound
        "table1": st.cost_differences(costs, ec.reference) if len(ec.algorithms) > 1 else [],
        "table2": st.collision_table(collided, ec.reference),
        "algorithms": per_alg,
        "sessions": saved.get("sessions", []),
        "wall_s": float(sum(s.get("wall_s", 0.0) for s in saved.get("sessions", []))),
    }
    ckpt.write_json(eval_dir / "results.json", _clean(results))
    paths = {}
    if figures:
        paths = figs.all_figures(ec, eval_dir, curves, training, per_alg, results["b"])
    results["figures"] = {k: str(Path(v).relative_to(eval_dir)) for k, v in paths.items()}
    (eval_dir / "report.md").write_text(report_markdown(ec, results))
    ckpt.write_json(eval_dir / "results.json", _clean(results))
    return results


def held_out_certificates(eval_dir: Path, alg: str, trials: int) -> dict[str, list]:
    """{target: [its claim in trial t, or None]} from the training runs' certificate.json files."""
    from ..certification import CERTIFICATE, TARGETS

    out: dict[str, list] = {t: [] for t in TARGETS}
    for trial in range(trials):
        path = train_dir(eval_dir, alg, trial) / CERTIFICATE
        claims = {c["target"]: c for c in ckpt.read_json(path)["targets"]} if path.is_file() else {}
        for target in TARGETS:
            out[target].append(claims.get(target))
    return out


# ---- the report --------------------------------------------------------------------------------


def certificates_markdown(results: dict) -> str:
    """Table III: the held-out certificates of each algorithm's final policies and mean gains."""
    lines = ["| algorithm | target | K | certified P(collision): median [min, max] | certified expected cost: median [min, max] | trials |",
             "|---|---|---|---|---|---|"]
    for alg, a in results["algorithms"].items():
        for target, claims in (a.get("certified") or {}).items():
            got = [c for c in claims if c is not None]
            if not got:
                continue
            lines.append(f"| {alg.upper()} | {target} | {got[0]['K']} | {_range([c['collision_bound'] for c in got], pct=True, center=np.median)} "
                         f"| {_range([c['cost_bound'] for c in got], center=np.median)} | {len(got)} of {len(claims)} |")
    return "\n".join(lines) if len(lines) > 2 else "(no training run was certified: --certify-samples 0)"


def _f(x, spec=".3g") -> str:
    return "undefined" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def _p(x) -> str:
    return "n/a" if x is None else f"{x:.2g}"


def _pct(x) -> str:
    return f"{100 * x:.1f}%"


def _range(values, spec=".3g", pct=False, center=np.mean) -> str:
    vals = [v for v in values if v is not None and np.isfinite(v)]
    if not vals:
        return "undefined"
    f = _pct if pct else (lambda v: format(v, spec))
    und = len(values) - len(vals)
    return f"{f(float(center(vals)))} [{f(min(vals))}, {f(max(vals))}]" + (f" ({und} undefined)" if und else "")


def _bound_range(values, trivial: float) -> str:
    """Bounds over trials, median [min, max], where a bound at or above the trivial one (b, or 1) reads
    "vacuous" instead of a number beyond it (an LSFD bound of 7.3e10 with b = 20 certified nothing)."""
    vals = [v for v in values if v is not None and np.isfinite(v)]
    if not vals:
        return "undefined"
    vacuous = sum(v >= trivial for v in vals)
    if float(np.median(vals)) >= trivial:
        return f"vacuous (>= {trivial:g}) in {vacuous} of {len(values)} trials"
    f = lambda v: f">= {trivial:g} (vacuous)" if v >= trivial else format(v, ".3g")  # noqa: E731
    und = len(values) - len(vals)
    return (f"{f(float(np.median(vals)))} [{f(min(vals))}, {f(max(vals))}]" + (f" ({und} undefined)" if und else "")
            + (f" ({vacuous} vacuous)" if vacuous else ""))


def table1_markdown(results: dict) -> str:
    ref = results["reference"]
    lines = [
        f"| {ref.upper()} minus | mean diff. | 95% CI, {results['config']['trials']}x{results['config']['test_contexts']} matched pairs | p | p (Holm) "
        f"| 95% CI over {results['config']['trials']} trial means | p | p (Holm) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results["table1"]:
        a, b = r["pooled"], r["trials"]
        lines.append(
            f"| {r['algorithm'].upper()} | {_f(a['mean'], '.4g')} | ({_f(a['ci'][0], '.4g')}, {_f(a['ci'][1], '.4g')}) | {_p(a['p'])} | {_p(a.get('p_holm'))} "
            f"| ({_f(b['ci'][0], '.4g')}, {_f(b['ci'][1], '.4g')}) | {_p(b['p'])} | {_p(b.get('p_holm'))} |"
        )
    return "\n".join(lines)


TABLE2_NOTE = ("The interval is two-way cluster-robust (policies and test contexts as clusters; "
               "coordinator/evaluation/stats.py, two_way_ci): all policies of a task meet the same test contexts, so "
               "the T x K flags are not independent, and the pooled Clopper-Pearson interval, which assumes they are, "
               "is too narrow.")


def table2_markdown(results: dict) -> str:
    """Table II with each row's two-way cluster-robust interval (ci_two_way), and the note that says why."""
    lines = [
        "| algorithm | collision prob. (pooled) | 95% CI, two-way cluster-robust | per trial: mean [min, max] | McNemar vs "
        f"{results['reference'].upper()}: p (Holm) |",
        "|---|---|---|---|---|",
    ]
    for r in results["table2"]:
        mc = r.get("mcnemar_vs_reference")
        # A results.json written before ci_two_way has only the pooled interval: shown, and named for what it is.
        lo, hi = r.get("ci_two_way", r["ci"])
        naive = "" if "ci_two_way" in r else " (pooled Clopper-Pearson: too narrow)"
        lines.append(
            f"| {r['algorithm'].upper()} | {_pct(r['rate'])} ({r['k']}/{r['n']}) | [{_pct(lo)}, {_pct(hi)}]{naive} "
            f"| {_range([p['rate'] for p in r['per_trial']], pct=True)} | {'' if mc is None else _p(mc.get('p_holm'))} |"
        )
    return "\n".join(lines) + "\n\n" + TABLE2_NOTE


def algorithms_markdown(results: dict) -> str:
    lines = [
        "| algorithm | test cost: mean [min, max] over trials | final training batch cost: mean [min, max] | in-run bound on cost, last iteration: median [min, max] "
        "| in-run bound on P(collision), last iteration: median [min, max] | bound undefined (share of iterations) | certificate on the test batch: cost, median [min, max] | train wall s per run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for alg, a in results["algorithms"].items():
        lines.append(
            f"| {alg.upper()} | {_range(a['test_cost_per_trial'])} | {_range(a['final_train_cost'])} | {_bound_range(a['final_bound_cost'], results['b'])} "
            f"| {_bound_range(a['final_bound_collision'], 1.0)} | {_pct(a['bound_undefined_fraction'])} | {_bound_range(a['test_bound_cost'], results['b'])} "
            f"| {_range(a['train_wall_s'], '.0f')} |"
        )
    return "\n".join(lines)


def exceedance_markdown(results: dict) -> str:
    out = []
    for alg, a in results["algorithms"].items():
        e = a.get("exceedance")
        if not e or not e["checked"]:
            continue
        pairs = [(p, c) for p, c in zip(a["final_predicted_bound"], a["test_cost_per_trial"]) if p is not None and np.isfinite(p)]
        if pairs:
            over = sum(c > p for p, c in pairs)
            out.append(
                f"- {alg.upper()}, final policy: its predicted bound was exceeded by its mean cost on the "
                f"{results['config']['test_contexts']} test contexts in **{over} of {len(pairs)}** trials "
                f"(predicted minus test cost: {_range([p - c for p, c in pairs], '.3g')})."
            )
        per = ", ".join(f"{p['exceeded']}/{p['checked']}" for p in e["per_run"])
        out.append(
            f"- {alg.upper()}: the empirical mean cost of the fresh batch exceeded the bound predicted for its policy in "
            f"**{e['exceeded']} of {e['checked']}** iterations ({_pct(e['rate'])}); per trial {per}."
        )
        for r, it, pred, cost in e["where"][:10]:
            out.append(f"  - trial {r}, iteration {it}: predicted {pred:.4g}, batch mean {cost:.4g}")
    return "\n".join(out) or "- no algorithm of this evaluation predicts a bound (PROPS does)."


def report_markdown(ec: EvalConfig, results: dict) -> str:
    figs = results.get("figures", {})
    sessions = results.get("sessions", [])
    m = sessions[-1]["machine"] if sessions else machine()
    hp = "\n".join(f"- {alg}: `{json.dumps(v, sort_keys=True)}`" for alg, v in ec.hyperparameters.items()) or "- every algorithm at its defaults"
    fig_lines = []
    captions = {
        "convergence": "Convergence during training (paper Fig. 6): empirical cost, collision probability, the in-run bound (eq. 5: not a guarantee) on cost and on P(collision) per iteration; line: mean over trials, band: min to max; a gap where the bound is undefined in some trial; a bound above b (or 1) is drawn at b (or 1), the trivial bound it is no better than",
        "bound": f"{ec.reference.upper()}'s in-run bound predicted for each new policy against the empirical cost of the batch it then drew (paper Figs. 3 and 5); trial 0 bold, the others faint",
        "trajectories_first": f"{ec.reference.upper()}, trial 0: rollouts of the first policy on the static obstacle set (paper Figs. 2 and 4); red: collided",
        "trajectories_last": f"{ec.reference.upper()}, trial 0: rollouts of the final policy",
        "test": "Test costs of the final policies: per-trial mean test cost and collision probability",
    }
    for key, caption in captions.items():
        if key in figs:
            fig_lines.append(f"![{key}]({figs[key]})\n\n*{caption}.*\n")
    return f"""# Evaluation {ec.eval_id}: {ec.task}

Regenerate: `props-coord evaluate --task {ec.task} --trials {ec.trials} --test-contexts {ec.test_contexts} --max-iterations {ec.max_iterations} -M {ec.M} -L {ec.L} --seed {ec.seed} --algorithms {",".join(ec.algorithms)}{f" --hyperparameters {ec.hyperparameters_source}" if ec.hyperparameters_source and ec.hyperparameters_source != DEFAULT_SOURCE else ""}`

| setting | value |
|---|---|
| task | {ec.task} {json.dumps(ec.task_params) if ec.task_params else "(default parameters)"} |
| training | {ec.trials} trials x {len(ec.algorithms)} algorithms, {ec.max_iterations} iterations of M = {ec.M}, replay L = {ec.L}, delta = {ec.delta} |
| seeds | trial t trains on seed root {ec.seed} + t ({", ".join(str(s) for s in results["train_seeds"][:12])}{", ..." if ec.trials > 12 else ""}), the same for every algorithm; test contexts: seed root {results["eval_seed"]}, the same for every policy |
| test | K = {ec.test_contexts} contexts per final policy (common random numbers: same contexts and normal draws) |
| wall time | {results["wall_s"]:.0f} s over {len(sessions)} invocation(s) |
| machine | {m.get("cpus")} cores, {m.get("processor")}, {m.get("platform")}, Python {m.get("python")} |

Hyperparameters ({ec.hyperparameters_source or "defaults"}):
{hp}

## Table I: mean cost difference {ec.reference.upper()} minus each algorithm on the test contexts

Negative: {ec.reference.upper()} is better. Matched pairs: sample k of trial t of both policies saw the same
context and normal draw. The first CI pools all T x K pairs (the paper's test, the trained policies held
fixed); the second treats the T trials as the replicates (it includes the variability of training).
Holm's step-down correction across the {max(len(ec.algorithms) - 1, 0)} comparisons of each family.

{table1_markdown(results) if results["table1"] else "(one algorithm only)"}

## Table II: collision probability of the final policies on the test contexts

{table2_markdown(results)}

## Table III: held-out certificates (which method yields the best certified controller)

Each final policy, and its mean gains (the controller a robot runs), certified on K rollouts drawn
after training from seed streams no training batch uses: a run's certificates (policy and controller,
cost and collision) are claim 1 of its ledger and hold jointly with probability >= 1 - delta_1 =
{1 - ec.delta * 6 / math.pi ** 2:.2%} (delta_1 = delta 6 / pi^2 of the run's delta = {ec.delta:g}, split over
the four bounds: docs/algorithms.md); the true collision probability and expected cost are at most
these. Each row is a claim of its own run: the best of them, picked here, is no claim until it is
certified again on fresh samples after the pick. Clopper-Pearson for collisions, a betting
confidence bound for cost.

{certificates_markdown(results)}

## Per algorithm

{algorithms_markdown(results)}

The bounds during training are the in-run bound (the paper's eq. 5 on the replay of the last L batches,
at delta/2 each): computed on the data that chose the policy, they are not a guarantee, and not robust to
lies (training samples may hold lies no audit caught). A bound on cost at or above b = {results["b"]:g} (every cost is at most b), or on
P(collision) at or above 1, is vacuous: it is reported, but it certifies nothing. "Certificate on the test batch" is the same bound of the fixed final policy on its
K test samples alone: the policy was fixed before those samples were drawn, so it holds as stated.

## The bound as a predictor (the paper: never exceeded in 100 car iterations, once in 100 quadrotor iterations)

{exceedance_markdown(results)}

## Figures

{chr(10).join(fig_lines) or "(none)"}
"""
