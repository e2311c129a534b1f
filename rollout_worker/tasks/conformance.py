"""The task contract as a checker: run it on a Task to learn whether workers and audits can trust it.

Pure functions, no bus. check_task(task) draws gains from the task's default policy and context
seeds from np.random.default_rng(seed) (over the whole uint64 range, as a run's seeds are),
simulates them all at once, again, in groups, one by one, reversed, duplicated, beside other rows,
prepared ahead and rebuilt from the spec, and returns a ConformanceReport: every check passed,
failed (saying what is wrong and how to fix it) or skipped (a check it builds on failed), and the
measured speed. `props-coord check-task NAME` prints it; docs/tasks.md is the contract it tests.

    report = check_task(MyTask())
    report.passed, report.failed, report["determinism"].message, report.speed.rollouts_per_s
"""
from __future__ import annotations

import dataclasses
import inspect
import json
import math
import numbers
import time
import traceback
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from .base import SimResult, Task

PASS, FAIL, SKIP = "pass", "fail", "skip"

CHECKS = ("attributes", "default_policy", "spec", "outputs", "bounds", "collisions", "determinism",
          "row_independence", "prepare", "trajectories", "speed")
"""Every check, in the order a report lists them."""

SPEC_FIELDS = ("name", "version", "params", "distribution")  # the top level make_task accepts
WIDE_SIGMAS = 30.0  # two rows of the bounds check lie this many sigmas from mu_0: policies move
MIN_ROWS = 4  # groups 1 + 2 + rest need at least this many rows
SPEC_ROWS = 8  # rows a task rebuilt from its spec simulates (hidden state shows on any row)
SPEED_MIN_S = 0.1  # the speed figure is the best of full batches repeated for at least this long
SPEED_MAX_CALLS = 50
PASSES = 10  # the grouping checks simulate about this many times the rows they use (time budget)

RANDOMNESS = ("draw every random number from a generator seeded by that row's seed, e.g. "
              "np.random.default_rng(int(seeds[b])) (or default_rng([int(seeds[b]), STREAM]) for a second stream); "
              "never from global or unseeded state (np.random.*, random.*, torch's default generator, time, "
              "os.urandom), and keep no state from one call to the next")
ROW_ONLY = ("row b must depend on (gains[b], seeds[b]) only: one generator per row, never one for the batch "
            "(default_rng(seeds[0]).normal(size=B) ties every row to the batch), no statistic across rows "
            "(means, normalisation, a shared step size or early stop), and no batch-size-dependent arithmetic "
            "(a matrix product over the batch axis may round differently for another B: compute per row)")


@dataclass(frozen=True)
class Check:
    """One named check: status "pass", "fail" or "skip"; the message says what was checked or, on
    failure, what is wrong and how to fix it."""

    name: str
    status: str
    message: str

    @property
    def passed(self) -> bool:
        return self.status == PASS


@dataclass(frozen=True)
class Speed:
    """simulate in one process on batches of `batch` rollouts: the best of `calls` timed calls."""

    rollouts_per_s: float
    steps_per_s: float  # rollouts/s x n_steps
    batch: int
    seconds: float  # of the best call
    calls: int


@dataclass(frozen=True)
class ConformanceReport:
    """What check_task found: `checks` in CHECKS order, `speed` (None when simulate never ran cleanly)."""

    task: str
    version: Any
    samples: int
    rows: int  # rows the grouping checks used: `samples` unless the time budget asked for fewer
    seed: int
    checks: tuple[Check, ...]
    speed: Speed | None
    seconds: float

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def failed(self) -> tuple[str, ...]:
        """Names of the checks that did not pass (failed or skipped)."""
        return tuple(c.name for c in self.checks if not c.passed)

    def __getitem__(self, name: str) -> Check:
        for c in self.checks:
            if c.name == name:
                return c
        raise KeyError(f"no check {name!r}; the checks are {', '.join(CHECKS)}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def text(self) -> str:
        """The report as a person reads it: a heading, one line per check, the verdict."""
        width = max(len(c.name) for c in self.checks)
        lines = [f"task {self.task!r} version {self.version!r}: {self.samples} samples from its default policy, "
                 f"seed {self.seed}" + (f" (grouping checks on {self.rows} rows, to stay in the time budget)"
                                        if self.rows < self.samples else "") + f"; checked in {_secs(self.seconds)}", ""]
        for c in self.checks:
            lines.append(f"  {c.status.upper():4}  {c.name:{width}}  {c.message}")
        lines.append("")
        fail = [c.name for c in self.checks if c.status == FAIL]
        skip = [c.name for c in self.checks if c.status == SKIP]
        if not fail and not skip:
            lines.append(f"all {len(self.checks)} checks pass")
        else:
            lines.append(f"{len(fail)} of {len(self.checks)} checks failed: {', '.join(fail)}"
                         + (f"; {len(skip)} not run until they pass: {', '.join(skip)}" if skip else "")
                         + " (the contract: docs/tasks.md)")
        return "\n".join(lines)


def check_task(task: Task, *, samples: int = 64, seed: int = 0, time_budget_s: float = 30.0,
               max_rollout_s: float | None = None) -> ConformanceReport:
    """Check `task` against the task contract (docs/tasks.md) on `samples` rollouts.

    samples: rows drawn from task.default_policy(), seeds from np.random.default_rng(seed);
    time_budget_s: about how long the whole check may take; a slow task has its grouping checks run
    on fewer rows (at least 4) rather than taking longer; max_rollout_s: the speed check fails when
    one rollout takes longer (None: speed is only measured). Exceptions raised by the task become
    failed checks naming where they were raised; nothing the task does escapes but KeyboardInterrupt."""
    if isinstance(samples, bool) or not isinstance(samples, numbers.Integral) or samples < MIN_ROWS:
        raise ValueError(f"samples must be an int >= {MIN_ROWS}, got {samples!r}")
    return _Checker(task, int(samples), int(seed), float(time_budget_s), max_rollout_s).run()


# -- the checks -------------------------------------------------------------------------------------
class _InterfaceChecks:
    """The checks of what a task declares and returns: its attributes, default policy, outputs and
    spec (each records its Check on the _Checker that runs it)."""

    # attributes ---------------------------------------------------------------------------------
    def attributes(self) -> None:
        task, cls, bad = self.task, type(self.task), []

        def get(attr: str, default=None):
            try:
                return getattr(task, attr, default)
            except Exception as e:  # a property that raises
                bad.append(f"{attr} raised {self.raised(e)}")
                return _RAISED

        name = get("name")
        if name is not _RAISED and not (isinstance(name, str) and name and name == name.strip() and " " not in name):
            bad.append(f"name must be a non-empty str without spaces (the entry point's name, e.g. 'my-robot'), got {name!r}")
        version = get("version")
        if version is not _RAISED and not (isinstance(version, int) and not isinstance(version, bool) and version >= 0):
            bad.append(f"version must be an int >= 0 (bump it whenever simulate's results change), got {version!r}")
        names = get("gain_names")
        if names is not _RAISED:
            if not (isinstance(names, (tuple, list)) and names and all(isinstance(g, str) and g for g in names)):
                bad.append(f"gain_names must be a non-empty tuple of non-empty str, one per gain, got {names!r}")
            elif len(set(names)) != len(names):
                bad.append(f"gain_names must be unique (a gain is set by name: --gains k1=..), got {list(names)}")
            else:
                n = get("n")
                if n is not _RAISED and n != len(names):
                    bad.append(f"n is {n!r} but there are {len(names)} gain_names; leave Task.n alone")
                elif n is not _RAISED:
                    self.n = len(names)
        b = get("cost_bound")
        if b is not _RAISED:
            if _real(b) and math.isfinite(b) and b > 0:
                self.b = float(b)
            else:
                bad.append(f"cost_bound (b) must be a finite number > 0, declared before any rollout, got {b!r}")
        steps = get("n_steps")
        if steps is not _RAISED:
            if _count(steps):
                self.steps = int(steps)
            else:
                bad.append(f"n_steps must be an int >= 1 (integration steps per rollout), got {steps!r}")
        for attr, what in (("work_per_rollout", "one rollout's time in integration-step equivalents; workers bound a lease's time by it"),
                           ("bytes_per_rollout", "the memory one rollout holds; workers bound a lease's memory by it")):
            v = get(attr, 1)
            if v is not _RAISED and not _count(v):
                bad.append(f"{attr} must be an int >= 1 ({what}), got {v!r}")
        desc = get("description", "")
        if desc is not _RAISED and not (isinstance(desc, str) and "\n" not in desc):
            bad.append(f"description must be one line of text, got {desc!r}")
        threshold = get("default_bound_threshold", None)
        if threshold is not _RAISED and threshold is not None:
            if not (_real(threshold) and math.isfinite(threshold) and threshold > 0
                    and (self.b is None or threshold < self.b)):
                bad.append(f"default_bound_threshold must be None (run to max_iterations) or a number in (0, b), "
                           f"got {threshold!r}" + (f" with b = {self.b:g}" if self.b is not None else ""))
        axes = get("position_axes", None)
        if axes is not _RAISED and axes is not None:
            if not (isinstance(axes, tuple) and len(axes) in (2, 3) and len(set(axes)) == len(axes)
                    and all(isinstance(a, int) and not isinstance(a, bool) and a >= 0 for a in axes)):
                bad.append(f"position_axes must be None or 2 or 3 distinct trajectory column indices, e.g. (0, 1), got {axes!r}")
        default_spec = cls.spec is Task.spec or getattr(cls.from_spec, "__func__", None) is Task.from_spec.__func__
        params_cls = getattr(cls, "Params", None)
        if default_spec:
            if not (isinstance(params_cls, type) and dataclasses.is_dataclass(params_cls)):
                bad.append(f"Params must be a frozen dataclass of every parameter simulate depends on "
                           f"(Task.spec and Task.from_spec build on it), got {params_cls!r}")
            else:
                if not params_cls.__dataclass_params__.frozen:
                    bad.append(f"Params ({params_cls.__name__}) must be frozen: @dataclass(frozen=True), so a published "
                               "spec cannot drift from what is simulated")
                params = get("params")
                if params is not _RAISED and not isinstance(params, params_cls):
                    bad.append(f"task.params must be a {params_cls.__name__}, got {type(params).__name__}")
        if bad:
            self.set("attributes", FAIL, "; ".join(bad))
        else:
            plural = "s" if self.steps != 1 else ""
            self.set("attributes", PASS, f"{self.n} gains ({', '.join(names)}), b = {self.b:g}, "
                                         f"{self.steps} step{plural} per rollout, version {version}")

    # default_policy -------------------------------------------------------------------------------
    def default_policy(self) -> None:
        if self.n is None:
            self.set("default_policy", SKIP, "not run: the gain count is unknown (attributes failed)")
            return

        def step() -> str:
            out = self.task.default_policy()
            if not (isinstance(out, tuple) and len(out) == 2):
                raise _Fail(f"default_policy() must return (mu_0, sigma_0), got {type(out).__name__}")
            mu, sigma = (np.asarray(v, dtype=np.float64) for v in out)
            bad = [f"{what} has shape {v.shape}, expected ({self.n},): one entry per gain name"
                   for what, v in (("mu_0", mu), ("sigma_0", sigma)) if v.shape != (self.n,)]
            if not bad:
                if not np.all(np.isfinite(mu)):
                    bad.append(f"mu_0 must be finite, got {mu.tolist()}")
                if not np.all(np.isfinite(sigma) & (sigma > 0)):
                    bad.append(f"sigma_0 must be finite and > 0 in every gain, got {sigma.tolist()}")
            if bad:
                raise _Fail("; ".join(bad))
            self.policy = (mu, sigma)
            return f"mu_0 {_short(mu)}, sigma_0 {_short(sigma)}"

        self.guard("default_policy", step)

    def draw(self) -> None:
        mu, sigma = self.policy
        S, n = self.S, self.n
        rng = np.random.default_rng(self.seed)
        self.G = mu + sigma * rng.standard_normal((S, n))
        self.Z = rng.integers(0, 2**64, size=S, dtype=np.uint64, endpoint=False)
        # Both ends of the range: a seed cast to a signed or a 32-bit integer breaks on these.
        self.Z[0], self.Z[-1] = 0, 2**64 - 1
        # Rows far from mu_0 (training moves the policy): costs must stay in [0, b] for any finite gains.
        self.W = np.stack([np.zeros(n), -mu, mu + WIDE_SIGMAS * sigma * rng.standard_normal(n),
                           mu - WIDE_SIGMAS * sigma * rng.standard_normal(n)])
        self.WZ = rng.integers(0, 2**64, size=len(self.W), dtype=np.uint64, endpoint=False)
        # Other rows for the independence check.
        self.G2 = mu + sigma * rng.standard_normal((S, n))
        self.Z2 = rng.integers(0, 2**64, size=S, dtype=np.uint64, endpoint=False)

    # outputs ---------------------------------------------------------------------------------------
    def outputs(self) -> None:
        def step() -> str:
            bad = []
            g, z = self.G.copy(), self.Z.copy()
            try:
                first = self.task.simulate(g[:1], z[:1])  # compiles whatever compiles, outside the timings
                t = time.perf_counter()
                res = self.task.simulate(g, z)
                self.timings.append(time.perf_counter() - t)
            except Exception as e:
                hint = ("; seeds are uint64 over the whole range [0, 2**64) (this check draws 0 and 2**64 - 1 too): "
                        "pass int(seed) to np.random.default_rng, never to an API that takes a 32-bit or signed seed"
                        if isinstance(e, OverflowError) or "seed" in str(e).lower() else "")
                raise _Fail(f"simulate raised {self.raised(e)}{hint}") from None
            bad += _shape_problems(first, 1) + _shape_problems(res, self.S)
            if not (np.array_equal(g, self.G) and np.array_equal(z, self.Z)):
                bad.append("simulate changed its gains or seeds argument in place: the worker submits those very gains, "
                           "and the coordinator refuses results whose gains it did not draw; work on a copy")
            if bad:
                raise _Fail("; ".join(dict.fromkeys(bad)))
            self.A = res
            self.choose_rows()
            again = self.simulate(self.G, self.Z, timed=True)  # the same call: not repeatable, nothing else can hold
            self.again_differs = "; ".join(_shape_problems(again, self.S)) or _differ(again, self.A, np.arange(self.S))
            return f"SimResult: costs ({self.S},) float64, collided ({self.S},) bool, trajectories None; inputs left unchanged"

        self.guard("outputs", step)

    def choose_rows(self) -> None:
        """Rows the grouping checks use: all of them unless that would take well past the time budget."""
        per_row = max(self.timings[0] / self.S, 1e-9)
        left = self.budget - (time.perf_counter() - self.t0)
        fit = int((left - self.S * per_row) / (PASSES * per_row))  # after one more full batch (the repeat)
        self.k = self.S if fit >= self.S else max(MIN_ROWS, fit)

    # spec ------------------------------------------------------------------------------------------
    def spec(self) -> None:
        def step() -> str:
            task, cls = self.task, type(self.task)
            spec = task.spec
            if not isinstance(spec, dict):
                raise _Fail(f"spec must be a dict {{'name', 'version', 'params'}}, got {type(spec).__name__}")
            bad = []
            missing = [k for k in ("name", "version", "params") if k not in spec]
            extra = sorted((str(k) for k in spec if k not in SPEC_FIELDS))
            if missing:
                bad.append(f"spec lacks {missing}")
            if extra:
                bad.append(f"spec has top-level field(s) {extra} that make_task refuses: put parameters under 'params'")
            if "name" in spec and spec["name"] != getattr(task, "name", None):
                bad.append(f"spec['name'] is {spec['name']!r} but the task's name is {getattr(task, 'name', None)!r}")
            if "version" in spec and spec["version"] != getattr(task, "version", None):
                bad.append(f"spec['version'] is {spec['version']!r} but the task's version is {getattr(task, 'version', None)!r}")
            if bad:
                raise _Fail("; ".join(bad))
            try:
                text = json.dumps(spec, allow_nan=False)
            except (TypeError, ValueError) as e:
                raise _Fail(f"spec is not plain JSON ({e}): use str, int, float (finite), bool, None, lists and dicts "
                            "(it is published to workers and written to config.json)") from None
            data = json.loads(text)
            try:
                again = cls.from_spec(json.loads(text))
            except Exception as e:
                raise _Fail(f"{cls.__name__}.from_spec(task.spec) refused its own spec: {self.raised(e)}") from None
            if type(again) is not cls:
                raise _Fail(f"{cls.__name__}.from_spec returned a {type(again).__name__}")
            spec2 = json.loads(json.dumps(again.spec, allow_nan=False))
            if spec2 != data:
                p1, p2 = (d.get("params") if isinstance(d.get("params"), dict) else {} for d in (data, spec2))
                diff = sorted(str(k) for k in set(p1) | set(p2) if p1.get(k, _RAISED) != p2.get(k, _RAISED))
                raise _Fail("the spec does not round-trip: from_spec(spec).spec != spec"
                            + (f" (params differ: {diff[:8]})" if diff else "")
                            + "; from_spec must build exactly the task the spec describes, every parameter from the spec")
            if self.A is None:
                return "JSON, round-trips through from_spec (not simulated: outputs failed)"
            if self.again_differs:
                raise _Skip("JSON and round-trips through from_spec; whether the rebuilt task simulates the same is not "
                            "checked: simulate does not even repeat itself (see determinism)")
            k = min(self.k, SPEC_ROWS)
            idx = np.arange(k)
            why = _differ(again.simulate(self.G[idx], self.Z[idx]), self.simulate(self.G[idx], self.Z[idx]), np.arange(k))
            if why:
                raise _Fail(f"a task rebuilt from the spec simulates differently ({why}): the spec misses something "
                            "simulate depends on (a constructor argument or attribute outside Params, a global, a file); "
                            "make it a parameter, because a worker builds the task from the spec alone")
            return f"JSON, round-trips through from_spec, and the rebuilt task simulates the same {k} rows bit for bit"

        self.guard("spec", step)



class _BehaviourChecks:
    """The checks of how a task behaves on the rows drawn: cost bounds, collisions, determinism, row
    independence, prepare, trajectories and speed (each returns its pass message or raises _Fail)."""

    # bounds and collisions ---------------------------------------------------------------------------
    def bounds(self) -> str:
        b, A = self.b, self.A
        problems = _bound_problems(A.costs, b, "with gains from the default policy")
        W = self.simulate(self.W, self.WZ)
        shape = _shape_problems(W, len(self.W))
        if shape:
            raise _Fail("for gains far from the default policy: " + "; ".join(shape))
        self.W_res = W
        problems += _bound_problems(W.costs, b, f"with gains far from it (0, -mu_0, mu_0 +- {WIDE_SIGMAS:g} sigma_0)")
        if problems:
            raise _Fail("; ".join(problems) + "; saturate: costs = np.where(collided | ~np.isfinite(costs), b, "
                        "np.clip(costs, 0, b)), with b the declared cost_bound: the PAC bound is valid only for costs in [0, b]")
        return f"{self.S} + {len(self.W)} costs finite in [0, b = {b:g}] (min {np.min(A.costs):.4g}, max {np.max(A.costs):.4g})"

    def collisions(self) -> str:
        b = self.b
        W = getattr(self, "W_res", None)
        costs = np.concatenate([self.A.costs] + ([W.costs] if W is not None else []))
        collided = np.concatenate([self.A.collided] + ([W.collided] if W is not None else []))
        wrong = np.flatnonzero(collided & (costs != b))
        if wrong.size:
            raise _Fail(f"{wrong.size} of {int(collided.sum())} collided rollouts cost other than b = {b:g} "
                        f"(e.g. {_show(costs[wrong[:3]])}): a collision costs exactly b, "
                        "costs = np.where(collided, b, costs); the coordinator refuses any other (collision_below_b)")
        if not collided.any():
            return f"no rollout collided among {costs.size}: nothing to check"
        return f"{int(collided.sum())} of {costs.size} rollouts collided, each costing exactly b"

    # determinism -------------------------------------------------------------------------------------
    def determinism(self) -> str:
        k = self.k
        rows = np.arange(k)
        failures = []

        def case(label: str, calls: list[np.ndarray]) -> None:
            """Simulate each index array of `calls` in its own call; the rows together must equal A's."""
            try:
                parts = [self.simulate(self.G[idx], self.Z[idx], timed=len(idx) == self.S) for idx in calls]
            except Exception as e:
                failures.append(f"{label}: raised {self.raised(e)}")
                return
            for idx, part in zip(calls, parts, strict=True):
                why = _shape_problems(part, len(idx)) or None
                why = "; ".join(why) if why else _differ(part, self.A, idx)
                if why:
                    failures.append(f"{label}: {why}")
                    return

        if self.again_differs:  # then every grouping differs too, and says nothing more
            raise _Fail(f"the same batch simulated again gives other results: {self.again_differs}. Results must be "
                        "bit-identical whatever the batch (audits re-simulate single samples, leases have any size, a "
                        "resumed run recomputes): " + RANDOMNESS)
        case("in groups of 1 + 2 + rest", [rows[:1], rows[1:3], rows[3:]])
        case("one row per call", [rows[i:i + 1] for i in range(k)])
        case("in reverse order", [rows[::-1]])
        case("with each row twice in a row", [np.repeat(rows[:(k + 1) // 2], 2)[:k]])
        if failures:
            raise _Fail("; ".join(failures) + ". Results must be bit-identical whatever the batch (audits re-simulate "
                        "single samples, leases have any size, a resumed run recomputes): " + ROW_ONLY)
        return (f"{self.S} rows at once = again; {k} rows in groups 1 + 2 + {k - 3} = one per call = reversed = "
                f"duplicated, bit for bit"
                + (f" (first {k} of {self.S} rows: time budget)" if k < self.S else ""))

    def row_independence(self) -> str:
        k = self.k
        failures = []
        for parity in (0, 1):
            keep = np.arange(k) % 2 == parity
            g = np.where(keep[:, None], self.G[:k], self.G2[:k])
            z = np.where(keep, self.Z[:k], self.Z2[:k])
            res = self.simulate(g, z)
            shape = _shape_problems(res, k)
            if shape:
                raise _Fail("; ".join(shape))
            got = SimResult(costs=np.asarray(res.costs)[keep], collided=np.asarray(res.collided)[keep])
            why = _differ(got, self.A, np.flatnonzero(keep))
            if why:
                failures.append(f"with the {'odd' if parity == 0 else 'even'} rows' gains and seeds changed, the others' "
                                f"results changed: {why}")
        if failures:
            raise _Fail("; ".join(failures) + ". " + ROW_ONLY)
        return f"each row's result unchanged when the other rows' gains and seeds change ({k} rows, twice)"

    # prepare ---------------------------------------------------------------------------------------
    def prepare(self) -> str:
        idx = np.arange(self.k)
        z = self.Z[idx].copy()
        prepared = self.task.prepare(z)
        if not np.array_equal(z, self.Z[idx]):
            raise _Fail("prepare changed its seeds argument in place; work on a copy")
        res = self.task.simulate(self.G[idx], self.Z[idx], prepared=prepared)
        plain = self.A if self.k == self.S else self.simulate(self.G[idx], self.Z[idx])  # the same batch, unprepared
        shape = _shape_problems(res, len(idx))
        why = "; ".join(shape) if shape else _differ(res, plain, np.arange(len(idx)) if plain is not self.A else idx)
        if why:
            raise _Fail(f"simulate(gains, seeds, prepared=prepare(seeds)) differs from simulate(gains, seeds): {why}. "
                        "prepare must compute exactly the seed-only part simulate would compute itself (same generators, "
                        "same order of draws), and simulate must use it as is")
        if prepared is None:
            return "prepare returns None (nothing done ahead); simulate(prepared=None) is the plain simulation"
        return f"simulate(prepared=prepare(seeds)) equals simulate(seeds) bit for bit ({len(idx)} rows)"

    # trajectories ------------------------------------------------------------------------------------
    def trajectories(self) -> str:
        axes = getattr(self.task, "position_axes", None)
        idx = np.arange(2)
        try:
            res = self.task.simulate(self.G[idx], self.Z[idx], trajectories=True)
        except (ValueError, NotImplementedError) as e:
            if axes is None:
                return f"none (simulate(trajectories=True) raised {type(e).__name__}; position_axes None: no trajectory figures)"
            raise
        shape = _shape_problems(res, 2, trajectories=True)
        if shape:
            raise _Fail("; ".join(shape))
        traj = res.trajectories
        if traj is None:
            if axes is not None:
                raise _Fail(f"position_axes is {axes} but simulate(trajectories=True) returns no trajectories: "
                            "return them (B, T+1, d), or set position_axes = None")
            return "none (position_axes None: no trajectory figures)"
        traj = np.asarray(traj)
        bad = []
        if not (traj.ndim == 3 and traj.shape[0] == 2 and traj.shape[1] >= 2 and np.issubdtype(traj.dtype, np.floating)):
            bad.append(f"trajectories must be a float array (B, T+1, d), got {traj.dtype} {traj.shape} for B = 2")
        elif axes is not None and max(axes) >= traj.shape[2]:
            bad.append(f"position_axes {axes} name columns beyond the trajectories' d = {traj.shape[2]}")
        elif not np.all(np.isfinite(traj)):
            bad.append("trajectories hold non-finite values")
        why = _differ(res, self.simulate(self.G[idx], self.Z[idx]), idx)
        if why:
            bad.append(f"asking for trajectories changes the results ({why}): recording must not alter the simulation")
        if bad:
            raise _Fail("; ".join(bad))
        return f"(B, {traj.shape[1]}, {traj.shape[2]}), results unchanged by recording" + (
            f", position columns {axes}" if axes is not None else ", position_axes None: no trajectory figures")

    # speed -----------------------------------------------------------------------------------------
    def speed(self) -> str:
        t_end = time.perf_counter() + SPEED_MIN_S
        while sum(self.timings) < SPEED_MIN_S and len(self.timings) < SPEED_MAX_CALLS and time.perf_counter() < t_end:
            self.simulate(self.G, self.Z, timed=True)
        s = self.speed_figure()
        per = 1.0 / s.rollouts_per_s
        text = (f"{_si(s.rollouts_per_s)} rollouts/s, {_si(s.steps_per_s)} rollout-steps/s, {_secs(per)} per rollout "
                f"(batches of {s.batch} in one process, best of {s.calls})")
        if self.max_rollout_s is not None and per > self.max_rollout_s:
            raise _Fail(f"{text}: one rollout takes longer than {_secs(self.max_rollout_s)}, so a worker's first lease "
                        "expires before it is done; shorten the rollout (fewer n_steps, a cheaper model) or give the "
                        "run longer leases ([lease] min_deadline_s)")
        return text


class _Checker(_InterfaceChecks, _BehaviourChecks):
    """One check of a task: the state the checks share, the order they run in, and how a failure is recorded."""

    def __init__(self, task: Task, samples: int, seed: int, time_budget_s: float, max_rollout_s: float | None):
        self.task, self.S, self.seed = task, samples, seed
        self.budget, self.max_rollout_s = time_budget_s, max_rollout_s
        self.results: dict[str, Check] = {}
        self.t0 = time.perf_counter()
        self.n: int | None = None
        self.b: float | None = None
        self.steps: int | None = None
        self.policy: tuple[np.ndarray, np.ndarray] | None = None
        self.A: SimResult | None = None  # all S rows at once: the reference every grouping is held to
        self.again_differs: str | None = None  # how the same batch simulated again differed from A
        self.timings: list[float] = []
        self.k = samples

    def run(self) -> ConformanceReport:
        self.attributes()
        self.default_policy()
        if self.policy is not None:
            self.draw()
            self.outputs()
        else:
            self.set("outputs", SKIP, f"not run: {self.missing('outputs')}")
        self.spec()
        for name, step in (("bounds", self.bounds), ("collisions", self.collisions), ("determinism", self.determinism),
                           ("row_independence", self.row_independence), ("prepare", self.prepare),
                           ("trajectories", self.trajectories), ("speed", self.speed)):
            why = self.missing(name)
            if why:
                self.set(name, SKIP, f"not run: {why}")
            else:
                self.guard(name, step)
        checks = tuple(self.results[c] for c in CHECKS)
        speed = self.speed_figure() if self.timings else None
        return ConformanceReport(task=str(_safe(lambda: self.task.name, type(self.task).__name__)),
                                 version=_safe(lambda: self.task.version, None), samples=self.S, rows=self.k, seed=self.seed,
                                 checks=checks, speed=speed, seconds=time.perf_counter() - self.t0)

    def missing(self, name: str) -> str | None:
        """Why check `name` cannot run (a check it builds on failed), or None."""
        if self.policy is None:
            return "no gains to simulate (default_policy failed)" if self.n is not None else "the gain count is unknown (attributes failed)"
        if self.A is None:
            return "simulate gave no usable result for a batch (outputs failed)"
        if name in ("bounds", "collisions") and self.b is None:
            return "cost_bound is not a valid b (attributes failed)"
        if name in ("row_independence", "prepare", "trajectories") and self.again_differs:
            return "simulate does not even repeat itself on the same batch (see determinism); fix that first"
        return None

    def set(self, name: str, status: str, message: str) -> None:
        self.results[name] = Check(name, status, message)

    def guard(self, name: str, step: Callable[[], str | None]) -> None:
        """Run one check: it returns its pass message or raises _Fail; anything else the task raises fails it."""
        try:
            self.set(name, PASS, step() or "ok")
        except _Fail as e:
            self.set(name, FAIL, str(e))
        except _Skip as e:
            self.set(name, SKIP, str(e))
        except Exception as e:  # the task's own code: say what it raised, and where
            self.set(name, FAIL, f"raised {self.raised(e)}")

    def raised(self, e: BaseException) -> str:
        """An exception as 'Type: message at file:line', the line in the task's module where there is one."""
        frames = traceback.extract_tb(e.__traceback__)
        try:
            mine = inspect.getsourcefile(type(self.task))
        except (TypeError, OSError):  # a class without a source file (built in a notebook, exec'd)
            mine = None
        at = next((f for f in reversed(frames) if f.filename == mine), frames[-1] if frames else None)
        return f"{type(e).__name__}: {e}" + (f" (at {at.filename}:{at.lineno})" if at else "")

    def speed_figure(self) -> Speed:
        best = max(min(self.timings), 1e-9)
        rate = self.S / best
        return Speed(rollouts_per_s=rate, steps_per_s=rate * (self.steps or 1), batch=self.S, seconds=best,
                     calls=len(self.timings))

    # helpers ---------------------------------------------------------------------------------------
    def simulate(self, gains: np.ndarray, seeds: np.ndarray, *, timed: bool = False) -> SimResult:
        g, z = np.array(gains, dtype=np.float64), np.array(seeds, dtype=np.uint64)
        t = time.perf_counter()
        res = self.task.simulate(g, z)
        if timed:
            self.timings.append(time.perf_counter() - t)
        return res


class _Fail(Exception):
    """A check's verdict: the message says what is wrong and how to fix it."""


class _Skip(Exception):
    """A check that cannot say anything: the message says which other check to fix first."""


_RAISED = object()


def _safe(get: Callable[[], Any], default: Any) -> Any:
    try:
        return get()
    except Exception:
        return default


def _real(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))


def _count(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_)) and v >= 1


def _shape_problems(res, B: int, *, trajectories: bool = False) -> list[str]:
    """What is wrong with simulate's return value for B rows (empty: nothing)."""
    if not isinstance(res, SimResult):
        return [f"simulate must return a SimResult(costs=..., collided=...) (rollout_worker.tasks.SimResult), "
                f"got {type(res).__name__}"]
    bad = []
    c, k = res.costs, res.collided
    if not (isinstance(c, np.ndarray) and c.shape == (B,) and c.dtype == np.float64):
        bad.append(f"costs must be a float64 array ({B},), got {_describe(c)}")
    if not (isinstance(k, np.ndarray) and k.shape == (B,) and k.dtype == np.bool_):
        bad.append(f"collided must be a bool array ({B},), got {_describe(k)}")
    if not trajectories and res.trajectories is not None:
        bad.append("trajectories must be None unless simulate(trajectories=True) asked for them (they cost every "
                   "lease memory)")
    return bad


def _bound_problems(costs: np.ndarray, b: float, where: str) -> list[str]:
    """What is wrong with costs for b (empty: nothing); `where` says which gains gave them."""
    bad = []
    nonfinite = np.flatnonzero(~np.isfinite(costs))
    if nonfinite.size:
        bad.append(f"{nonfinite.size} of {costs.size} costs {where} are not finite (rows {_rows(nonfinite)})")
    fin = np.isfinite(costs)
    above, below = np.flatnonzero(fin & (costs > b)), np.flatnonzero(fin & (costs < 0))
    if above.size:
        bad.append(f"{above.size} of {costs.size} costs {where} are above b = {b:g} (max {np.max(costs[above]):.6g}, "
                   f"rows {_rows(above)})")
    if below.size:
        bad.append(f"{below.size} of {costs.size} costs {where} are below 0 (min {np.min(costs[below]):.6g}, "
                   f"rows {_rows(below)})")
    return bad


def _differ(got: SimResult, ref: SimResult, idx: np.ndarray) -> str | None:
    """How got's rows differ from ref's rows idx (bit for bit), or None."""
    c, k = np.asarray(got.costs), np.asarray(got.collided)
    want_c, want_k = ref.costs[idx], ref.collided[idx]
    if c.shape != want_c.shape or k.shape != want_k.shape:
        return f"returned costs {c.shape}, collided {k.shape} for {len(idx)} rows"
    bad_c = ~((c == want_c) | (np.isnan(c) & np.isnan(want_c)))
    bad_k = k != want_k
    wrong = np.flatnonzero(bad_c | bad_k)
    if not wrong.size:
        return None
    parts = []
    fin = bad_c & np.isfinite(c) & np.isfinite(want_c)
    if fin.any():
        parts.append(f"max |cost difference| {np.max(np.abs(c[fin] - want_c[fin])):.3g}")
    if bad_k.any():
        parts.append(f"collided differs in {int(bad_k.sum())}")
    return f"{wrong.size} of {len(idx)} rows differ (samples {_rows(np.unique(idx[wrong]))}; {', '.join(parts) or 'NaN'})"


def _rows(rows: np.ndarray, most: int = 6) -> str:
    rows = [int(r) for r in rows]
    return ", ".join(map(str, rows[:most])) + (f", ... ({len(rows)} in all)" if len(rows) > most else "")


def _describe(v) -> str:
    if isinstance(v, np.ndarray):
        return f"{v.dtype} array {v.shape}"
    return type(v).__name__


def _show(values: np.ndarray) -> str:
    return ", ".join(f"{v:.6g}" for v in values)


def _short(v: np.ndarray, most: int = 6) -> str:
    return "(" + ", ".join(f"{x:.3g}" for x in v[:most]) + (", ..." if len(v) > most else "") + ")"


def _si(x: float) -> str:
    for scale, unit in ((1e9, " G"), (1e6, " M"), (1e3, " k")):
        if x >= scale:
            return f"{x / scale:.3g}{unit}"
    return f"{x:.3g}"


def _secs(s: float) -> str:
    return f"{s:.3g} s" if s >= 1 else f"{1e3 * s:.3g} ms" if s >= 1e-3 else f"{1e6 * s:.3g} us"


__all__ = ["CHECKS", "Check", "ConformanceReport", "Speed", "check_task"]
