"""The run's configuration: one typed value, from defaults, a TOML file, the command line and a resumed run.

Unknown or mistyped settings are refused with the name of the setting and how to fix it, because a
silently ignored typo ("detla = 0.01") would change what the certificate means. Types are checked by
the one validator of props.typed (driven by the field types below); ranges by RunConfig itself.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import secrets
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from props.typed import TypedError, from_dict
from protocol.keys import check_id
from protocol.messages import MAX_SAMPLES

from .leases import LeasePolicy

# Nothing here imports a task's module, the algorithms or the checkpoint module (numba, scipy) until a
# setting needs it: a refused option is answered in a fraction of a second (tests/test_cli.py).

# max_iterations is the backstop when a task's default bound threshold is out of reach, or it has none
# (each task declares its own: Task.default_bound_threshold; README "Choices").
DEFAULT_MAX_ITERATIONS = 200

# What decides a run's result (its batches, policies and bounds). A resumed run keeps these: its
# checkpoint was computed with them, and the result must be the one an uninterrupted run gives.
RESULT_SETTINGS = ("task", "task_params", "algorithm", "algorithm_config", "M", "L", "delta", "seed", "pipeline_depth",
                   "run_id", "run_dir")


# The algorithm name of a run given an algorithm object (coordinator.api.run(algorithm=obj)): the
# prefix, then the object's name. Only the same object can resume such a run.
CUSTOM_ALGORITHM = "custom:"


class ConfigError(ValueError):
    """A setting that cannot be used; the message names it."""


def _doc(default: Any, text: str, *, factory=None) -> Any:
    """A field with its default and the one line of help the CLI shows for it."""
    if factory is not None:
        return field(default_factory=factory, metadata={"doc": text})
    return field(default=default, metadata={"doc": text})


def option_name(setting: str) -> str:
    """The command-line option of a setting, as a user types it (-M, --bound-threshold)."""
    return f"-{setting}" if setting in ("M", "L") else "--" + setting.replace("_", "-")


@dataclass(frozen=True)
class RunConfig:
    task: str = _doc("car", "Task, by its registered name: car, quadrotor, quadratic, cartpole or a plugin's (props-worker --list-tasks; docs/tasks.md).")
    task_params: dict = _doc(None, "Overrides of the task's parameters ([task_params] in TOML; docs/vehicles.md).", factory=dict)
    algorithm: str = _doc("props", "props | rwr | reps | pgpe | lsfd | cmaes.")
    algorithm_config: dict = _doc(None, "The algorithm's hyperparameters ([algorithm_config] in TOML; docs/algorithms.md).", factory=dict)
    M: int = _doc(300, "Samples per batch (paper: 300); with --batch-seconds, the smallest batch it may choose.")
    batch_seconds: float = _doc(0.0, "Size M from the workers present, measured while iteration 0 is drawn: M = this many seconds of their work (at least -M, at most 100000); recorded, kept on --resume. 0: use -M.")
    L: int = _doc(20, "Batches kept in the replay, the window the bound is computed on (paper: 20).")
    delta: float = _doc(0.05, "The cost and collision bounds hold jointly with probability >= 1 - delta (paper: 0.05).")
    seed: int = _doc(0, "Seed root: sample j of iteration i depends on (seed, i, j) alone, whatever the workers.")
    bound_threshold: float | None = _doc(None, "Stop once the in-run bound on cost is at or below this (default: the task's; car 4.5, quadrotor 6.0, quadratic 2.0; none, stored as 0: no threshold, run to --max-iterations).")
    collision_threshold: float | None = _doc(None, "Also stop once the PAC bound on P(collision) is at or below this (default: no such rule).")
    max_iterations: int = _doc(DEFAULT_MAX_ITERATIONS, "Stop after this many batches.")
    pipeline_depth: int = _doc(0, "0: the paper's loop (batch k's policy from batches <= k - 1); 1: from batches <= k - 2, so workers draw batch k while the coordinator updates (PROPS only; docs/algorithms.md).")
    audit_fraction: float = _doc(0.02, "Share of each worker's samples in every batch the coordinator re-simulates (at least one); a mismatch quarantines the worker.")
    certify_audit_fraction: float = _doc(0.25, "The same share for the held-out certification samples, the certificate's own data.")
    certify_samples: int = _doc(-1, "Held-out rollouts that certify the final policy and its mean gains after the stopping rule (default: 10 times M; 0: none); with certify_until, the most drawn.")
    certify_until: str = _doc("", "Certify sequentially: draw blocks until the anytime-valid bounds prove the target, e.g. collision=0.05 or collision=0.05,cost=4.5[,block=500], or certify_samples are in ('not proven'); '' for a fixed K.")
    run_id: str = _doc("", "Run id, the key chunk of every message of the run (default: <task>-<random>).")
    run_dir: str = _doc("", "Run directory for config, progress, checkpoints and the final policy (default: runs/<run id>).")
    listen: tuple[str, ...] = _doc((), "Endpoint(s) of the embedded router (default: the --zenoh-config file's, else tcp/127.0.0.1:7447; tcp/0.0.0.0:7447 for other hosts).")
    connect: tuple[str, ...] = _doc((), "Router endpoint(s) to join as a client instead of embedding one, e.g. tcp/10.0.0.5:7447.")
    zenoh_config: str = _doc("", "Zenoh config file (TLS, access control; see deploy/).")
    worker_zenoh_config: str = _doc("", "Zenoh config file of the local workers (their certificate, with a secure profile).")
    local_workers: int = _doc(-1, "Worker processes on this machine (default: one per core; 0 for remote workers only).")
    coordinator_threads: int = _doc(-1, "Threads of the coordinator's bound computations (default: the cores its local workers leave, at least 1); never changes a result.")
    lease: LeasePolicy = _doc(None, "How leases are sized and timed ([lease] in TOML).", factory=LeasePolicy)
    checkpoint_seconds: float = _doc(1.0, "Checkpoint at most this often, in seconds of the run (0: after every iteration); one is written at the end of an iteration that caught a liar, at a stop (the first Ctrl-C, SIGTERM, props-coord stop) and at the end. A kill loses at most this much work, which --resume redoes to the same bytes.")
    link_lease_ms: int = _doc(3000, "Zenoh link lease in ms: how soon a silent worker's token is dropped.")
    # Settings that observe a run: kept in config.json, so that --resume goes on as the run was going.
    tensorboard: str = _doc("", "Write TensorBoard event files to DIR/<run id> (kept on --resume; '' for none).")
    tensorboard_figures_every: int = _doc(10, "With tensorboard: the policy's rollouts as an image every K iterations and at the last one (0: never).")
    state_key: str = _doc("", "File of the secret that signs the checkpoint manifests (HMAC-SHA-256), e.g. kept outside the run directory (default: RUN_DIR/state.key, made with mode 0600).")

    def __post_init__(self) -> None:
        self._check_ranges()
        self._check_task()
        self._check_task_params()
        self._check_algorithm_config()

    def _check_task(self) -> None:
        """After the ranges: loading a task's class imports its module (numba kernels for the vehicles)."""
        from rollout_worker.tasks import TaskSpecError, task_class

        try:
            task_class(self.task)
        except TaskSpecError as e:
            raise ConfigError(f"setting 'task': {e} (props-worker --list-tasks; a plugin's task needs its package installed here)") from None

    def _check_ranges(self) -> None:
        """The settings checked without importing anything: a bad number is refused at once."""
        def bad(name, why):
            raise ConfigError(f"setting '{name}': {why}")

        if self.certify_until:
            from .certification import parse_until  # light: numpy and props.sampling

            try:
                parse_until(self.certify_until)
            except ValueError as e:
                bad("certify_until", str(e))

        if not 2 <= self.M <= MAX_SAMPLES:
            bad("M", f"must be an integer in [2, {MAX_SAMPLES}] (the protocol's MAX_SAMPLES), got {self.M!r}")
        if not (self.batch_seconds == 0 or (math.isfinite(self.batch_seconds) and 0.05 <= self.batch_seconds <= 3600)):
            bad("batch_seconds", f"must be 0 (use -M) or seconds in [0.05, 3600], got {self.batch_seconds!r}")
        if self.batch_seconds and self.algorithm.startswith(CUSTOM_ALGORITHM):
            bad("batch_seconds", f"{self.algorithm!r} is an algorithm object, built for its own batch size: give M instead")
        if self.L < 1:
            bad("L", f"must be an integer >= 1, got {self.L!r}")
        if not 0 < self.delta < 1:
            bad("delta", f"must be in (0, 1), got {self.delta!r}")
        if not 0 <= self.seed < 2**63:
            bad("seed", f"must be an integer in [0, 2^63), got {self.seed!r}")
        if self.max_iterations < 1:
            bad("max_iterations", f"must be an integer >= 1, got {self.max_iterations!r}")
        if self.pipeline_depth not in (0, 1):
            # Deeper adds staleness and no overlap: one update per batch already runs beside it at 1.
            bad("pipeline_depth", f"must be 0 or 1, got {self.pipeline_depth!r}")
        if self.pipeline_depth and self.algorithm != "props":
            # PROPS weighs every batch of its window by the policy that drew it, so a window that
            # ends one batch early is still its estimator's domain; the baselines' updates assume
            # the newest batch was drawn from their current state.
            bad("pipeline_depth", f"pipelining needs an update that uses each batch's own sampling policy (props), not {self.algorithm!r}")
        for name in ("bound_threshold", "collision_threshold"):
            value = getattr(self, name)
            if name == "bound_threshold" and value == 0:
                continue  # none: no threshold
            if value is not None and not (math.isfinite(value) and value > 0):
                bad(name, f"must be a number > 0{' or none' if name == 'bound_threshold' else ''}, got {value!r}")
        for name in ("audit_fraction", "certify_audit_fraction"):
            if not 0 <= getattr(self, name) <= 1:
                bad(name, f"must be in [0, 1], got {getattr(self, name)!r}")
        if not (self.certify_samples == -1 or 0 <= self.certify_samples <= MAX_SAMPLES):
            bad("certify_samples", f"must be in [0, {MAX_SAMPLES}] (or -1 for 10 M), got {self.certify_samples}")
        if self.local_workers < -1:
            bad("local_workers", f"must be >= 0 (or -1 for one per core), got {self.local_workers}")
        if not (self.coordinator_threads == -1 or 1 <= self.coordinator_threads <= 1024):
            bad("coordinator_threads", f"must be in [1, 1024] (or -1 for the cores local workers leave), got {self.coordinator_threads}")
        if not (math.isfinite(self.checkpoint_seconds) and 0 <= self.checkpoint_seconds <= 3600):
            bad("checkpoint_seconds", f"must be seconds in [0, 3600] (0: after every iteration), got {self.checkpoint_seconds!r}")
        if self.link_lease_ms < 100:
            bad("link_lease_ms", f"must be >= 100, got {self.link_lease_ms}")
        if self.run_id:
            try:
                check_id(self.run_id, "run id")
            except ValueError as e:
                bad("run_id", str(e))

    def _check_task_params(self) -> None:
        """Refuse a bad [task_params] now, not once workers and the bus are up (it took ~18 s)."""
        from rollout_worker.tasks import TaskSpecError, default_task, make_task

        # The task's own wording speaks for a worker refusing a published spec ("this worker
        # knows"); here it is the user's setting, refused with the task's parameter names.
        known = default_task(self.task).spec["params"]
        unknown = sorted(set(self.task_params) - set(known), key=str)
        if unknown:
            raise ConfigError(f"setting 'task_params': unknown parameter(s) {unknown} of task {self.task!r}; "
                              f"its parameters are {sorted(known)} (docs/vehicles.md, docs/tasks.md)")
        try:
            make_task(self.task_spec())
        except TaskSpecError as e:
            raise ConfigError(f"setting 'task_params': {e}") from None

    def _check_algorithm_config(self) -> None:
        from props.algorithms import make_algorithm

        given = self.algorithm_config
        if self.algorithm.startswith(CUSTOM_ALGORITHM):
            # An object the Python API was given (coordinator.api.run): configured in Python, not here.
            if given:
                raise ConfigError(f"setting 'algorithm_config': {self.algorithm!r} is an algorithm object; configure it in Python")
            return
        if self.algorithm == "props":
            # PROPS minimizes the bound the run publishes: on another window or at another delta it
            # would leave the domain of the bound it is judged by (measured: L = 5 in a run of L = 20
            # made that bound undefined in 18 of 100 iterations).
            for name, run_value in (("L", self.L), ("delta", self.delta)):
                if name in given and given[name] != run_value:
                    raise ConfigError(
                        f"setting 'algorithm_config.{name}' = {given[name]!r} differs from the run's {name} = {run_value!r}: "
                        f"PROPS optimizes the bound the run certifies; set {option_name(name)} instead"
                    )
        if "M" in given and given["M"] != self.M:
            raise ConfigError(f"setting 'algorithm_config.M' = {given['M']!r} differs from the run's M = {self.M}; set -M instead")
        try:
            make_algorithm(self.algorithm, self.algorithm_hyperparameters())
        except (ValueError, TypeError) as e:
            raise ConfigError(f"setting 'algorithm_config' ({self.algorithm}): {e}") from None

    def task_spec(self) -> dict:
        """The complete spec of the task this run simulates: its defaults with task_params applied."""
        from rollout_worker.tasks import default_task

        spec = default_task(self.task).spec
        spec["params"].update(self.task_params)
        return spec

    def algorithm_hyperparameters(self) -> dict:
        """The algorithm's hyperparameters: its own table, with M (and L, delta for PROPS) from the run."""
        out = dict(self.algorithm_config)
        out["M"] = self.M
        if self.algorithm == "props":
            out.update(L=self.L, delta=self.delta)
        return out

    def resolved(self) -> "RunConfig":
        """Fill the '' / -1 / None placeholders with concrete values (saved in the run directory).
        The run id is drawn here: resolve once and keep the result (the run directory depends on it)."""
        run_id = self.run_id or f"{self.task}-{secrets.token_hex(3)}"
        workers = self.local_workers if self.local_workers >= 0 else (os.cpu_count() or 1)
        from rollout_worker.tasks import task_class

        threshold = self.bound_threshold if self.bound_threshold is not None else task_class(self.task).default_bound_threshold
        return dataclasses.replace(
            self,
            run_id=run_id,
            run_dir=self.run_dir or str(Path("runs") / run_id),
            local_workers=workers,
            # Measured (bench/bench_bound.py): beside workers on the same cores, one thread is as fast.
            coordinator_threads=self.coordinator_threads if self.coordinator_threads > 0 else max(1, (os.cpu_count() or 1) - workers),
            bound_threshold=threshold,
            # With --batch-seconds, "10 M" is of the M found: the coordinator resolves it once it is sized.
            certify_samples=self.certify_samples if self.certify_samples >= 0 or self.batch_seconds else min(10 * self.M, MAX_SAMPLES),
        )

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["listen"], d["connect"] = list(self.listen), list(self.connect)
        return d

    @classmethod
    def field_docs(cls) -> dict[str, str]:
        """{setting: one line of help}, for the CLI's options."""
        return {f.name: f.metadata.get("doc", "") for f in dataclasses.fields(cls)}

    @classmethod
    def default_of(cls, name: str) -> Any:
        f = next(f for f in dataclasses.fields(cls) if f.name == name)
        return f.default_factory() if f.default is dataclasses.MISSING else f.default  # type: ignore[misc]

    @classmethod
    def from_dict(cls, values: dict, where: str = "config") -> "RunConfig":
        """From a plain mapping (TOML, JSON, options): unknown or mistyped settings name themselves."""
        if not isinstance(values, dict):
            raise ConfigError(f"{where}: expected a table of settings, got {type(values).__name__}")
        try:
            return from_dict(cls, values, where)
        except TypedError as e:
            raise ConfigError(str(e)) from None

    @classmethod
    def from_sources(
        cls,
        options: dict,
        *,
        toml: dict | None = None,
        toml_path: str | Path | None = None,
        resumed: dict | None = None,
        resume_dir: str | Path | None = None,
    ) -> tuple["RunConfig", list[str]]:
        """The run's config from its sources, and notes for the user about what was not taken.

        options: the command line's settings (None: not given). toml: a --config file's settings.
        resumed: the saved settings of a run continued with --resume from resume_dir.
        A fresh run takes defaults < the file < the command line. A resumed run keeps the settings
        that decide its result (RESULT_SETTINGS): one given with another value is refused, naming
        the option and both values; given with the run's own value it is ignored and noted. The
        settings of where and how long it runs (endpoints, workers, the stopping rule) may change
        on resume and are noted when they do.
        """
        given = {k: v for k, v in options.items() if v is not None}
        if resumed is None:
            values = {**(toml or {}), **given}
            return cls.from_dict(values, where=f"--config {toml_path}" if toml_path else "options"), []
        saved = cls.from_dict(resumed, where=f"--resume {resume_dir}: its config.json")
        sources = [(f"--config {toml_path}", toml or {}, lambda k: f"'{k}'"), ("the command line", given, option_name)]
        notes, changes = [], {}
        for source, values, name in sources:
            unknown = sorted(set(values) - set(saved.to_dict()))
            if unknown:
                raise ConfigError(f"{source}: unknown setting(s) {unknown}; known settings: {sorted(saved.to_dict())}")
            for key, value in values.items():
                ours = cls.from_dict({**saved.to_dict(), key: value}, where=source)
                new, old = getattr(ours, key), getattr(saved, key)
                if key in RESULT_SETTINGS:
                    if new != old:
                        raise ConfigError(
                            f"--resume {resume_dir} keeps the settings that decide the run's result: {source} gives "
                            f"{name(key)} {value!r} but the run has {key} = {old!r}; drop it, or start a new run instead"
                        )
                    notes.append(f"{name(key)} from {source} ignored: --resume keeps the run's {key} = {old!r}")
                else:
                    changes[key] = value
                    if new != old:
                        notes.append(f"{key}: {old!r} -> {new!r} from {source} (the resumed run continues with it)")
        return cls.from_dict({**saved.to_dict(), **changes, "run_dir": str(resume_dir)}, where="--resume"), notes


# <protocol>/<address>[?<metadata>][#<config>], as zenoh spells an endpoint (docs/protocol.md).
_ENDPOINT = re.compile(r"(?P<proto>[A-Za-z][A-Za-z0-9+_-]*)/(?P<address>[^?#\s]+)(\?[^#\s]*)?(#\S*)?")
# The protocols whose address is host:port (a name, an IPv4 address or a bracketed IPv6 one).
_HOST_PORT = ("tcp", "udp", "tls", "quic", "ws")
_EXAMPLE = {"--listen": "tcp/127.0.0.1:7447 (tcp/0.0.0.0:7447 for other hosts)", "--connect": "tcp/10.0.0.5:7447"}


def check_endpoints(option: str, endpoints) -> None:
    """Refuse an endpoint zenoh would not parse, naming the option and the form to write, before
    anything opens (zenoh's own error is a Rust trace, and for --listen it came as a traceback)."""
    for ep in endpoints:
        m = _ENDPOINT.fullmatch(ep) if isinstance(ep, str) else None
        host, _, port = m["address"].rpartition(":") if m else ("", "", "")
        if m and m["proto"] in _HOST_PORT and not (host and port.isdigit() and int(port) <= 65535):
            raise ConfigError(f"{option} {ep}: a {m['proto']} endpoint needs a host and a port in [0, 65535], "
                              f"e.g. {_EXAMPLE.get(option, _EXAMPLE['--connect'])}")
        if not m:
            raise ConfigError(f"{option} {ep!r} is not a Zenoh endpoint: write <protocol>/<host>:<port>, "
                              f"e.g. {_EXAMPLE.get(option, _EXAMPLE['--connect'])}")


def load_toml(path: str | Path, option: str = "--config") -> dict:
    """A TOML file as a dict, or ConfigError naming the option and the file. For --config: the
    RunConfig names at top level and tables [task_params], [algorithm_config], [lease] (README)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{option} {p}: no such file")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{option} {p}: not valid TOML: {e}") from None


def read_saved_config(run_dir: str | Path) -> dict:
    """The settings a run directory was started with (its config.json), or ConfigError saying what is missing."""
    if not Path(run_dir).is_dir():
        raise ConfigError(f"--resume {run_dir}: no such directory")
    from .checkpoint import CONFIG

    path = Path(run_dir) / CONFIG
    if not path.is_file():
        raise ConfigError(f"--resume {run_dir}: no config.json there; is it a run directory of props-coord start?")
    try:
        saved = json.loads(path.read_text())
    except ValueError as e:
        raise ConfigError(f"--resume {run_dir}: {path} is not valid JSON ({e})") from None
    if not isinstance(saved, dict) or not isinstance(saved.get("config"), dict):
        raise ConfigError(f"--resume {run_dir}: {path} has no 'config' table")
    return saved["config"]
