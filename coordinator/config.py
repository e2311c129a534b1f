"""The run's configuration: one typed value, from defaults, a TOML file and the command line.

Unknown or mistyped settings are refused with the name of the setting and how to fix it, because a
silently ignored typo ("detla = 0.01") would change what the certificate means.
"""
from __future__ import annotations

import dataclasses
import os
import secrets
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from protocol.keys import check_id

from .leases import LeasePolicy

# The paper does not say where its runs stopped. Each task's default threshold is one its default
# policy starts well above (car 17.4, quadrotor 27.8 at iteration 0, M = 300) and PROPS reaches in
# about 50 (car) or 75 (quadrotor) iterations, i.e. in well under two minutes on 2 cores; measured,
# see README "Choices". max_iterations is the backstop when a threshold is out of reach.
DEFAULT_BOUND_THRESHOLD = {"car": 4.5, "quadrotor": 6.0, "quadratic": 2.0}
DEFAULT_MAX_ITERATIONS = 200


class ConfigError(ValueError):
    """A setting that cannot be used; the message names it."""


@dataclass(frozen=True)
class RunConfig:
    task: str = "car"  # car | quadrotor | quadratic
    task_params: dict = field(default_factory=dict)  # overrides of the task's parameters ([task.params] in TOML)
    algorithm: str = "props"  # props | rwr | reps | pgpe | lsfd | cmaes
    algorithm_config: dict = field(default_factory=dict)  # the algorithm's hyperparameters ([algorithm.config])
    M: int = 300  # samples per batch (paper: 300)
    L: int = 20  # batches kept in the replay (paper: 20)
    delta: float = 0.05  # the bound holds with probability >= 1 - delta (paper: 0.05)
    seed: int = 0  # seed root: sample j of iteration i depends on (seed, i, j) alone
    bound_threshold: float | None = None  # stop once the PAC bound on cost is at or below this (None: task default)
    collision_threshold: float | None = None  # also stop once the PAC bound on P(collision) is at or below this
    max_iterations: int = DEFAULT_MAX_ITERATIONS  # stop after this many batches
    run_id: str = ""  # key chunk of every message of this run ('' : generated)
    run_dir: str = ""  # where config, progress, checkpoints and the final policy go ('' : runs/<run_id>)
    listen: tuple[str, ...] = ()  # endpoints the embedded router listens on (() : the zenoh config's, else tcp/127.0.0.1:7447)
    connect: tuple[str, ...] = ()  # routers to join as a client instead of embedding one
    zenoh_config: str = ""  # a zenoh config file (TLS, access control; see deploy/)
    worker_zenoh_config: str = ""  # the zenoh config file of the local workers (their credentials, with a secure profile)
    local_workers: int = -1  # worker processes started on this machine (-1: one per core)
    lease: LeasePolicy = field(default_factory=LeasePolicy)
    link_lease_ms: int = 3000  # zenoh link lease: how soon a silent worker's token is dropped

    def __post_init__(self) -> None:
        def bad(name, why):
            raise ConfigError(f"setting '{name}': {why}")

        if self.task not in DEFAULT_BOUND_THRESHOLD:
            bad("task", f"unknown task {self.task!r}; choose one of {sorted(DEFAULT_BOUND_THRESHOLD)}")
        if not isinstance(self.M, int) or self.M < 2:
            bad("M", f"must be an integer >= 2, got {self.M!r}")
        if not isinstance(self.L, int) or self.L < 1:
            bad("L", f"must be an integer >= 1, got {self.L!r}")
        if not 0 < self.delta < 1:
            bad("delta", f"must be in (0, 1), got {self.delta!r}")
        if not isinstance(self.seed, int) or not 0 <= self.seed < 2**63:
            bad("seed", f"must be an integer in [0, 2^63), got {self.seed!r}")
        if not isinstance(self.max_iterations, int) or self.max_iterations < 1:
            bad("max_iterations", f"must be an integer >= 1, got {self.max_iterations!r}")
        for name in ("bound_threshold", "collision_threshold"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, (int, float)) and value > 0):
                bad(name, f"must be a number > 0, got {value!r}")
        if self.local_workers < -1:
            bad("local_workers", f"must be >= 0 (or -1 for one per core), got {self.local_workers}")
        if self.run_id:
            try:
                check_id(self.run_id, "run id")
            except ValueError as e:
                bad("run_id", str(e))

    def resolved(self) -> "RunConfig":
        """Fill the '' / -1 / None placeholders with concrete values (saved in the run directory)."""
        run_id = self.run_id or f"{self.task}-{secrets.token_hex(3)}"
        threshold = self.bound_threshold if self.bound_threshold is not None else DEFAULT_BOUND_THRESHOLD[self.task]
        return dataclasses.replace(
            self,
            run_id=run_id,
            run_dir=self.run_dir or str(Path("runs") / run_id),
            local_workers=self.local_workers if self.local_workers >= 0 else (os.cpu_count() or 1),
            bound_threshold=threshold,
        )

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["listen"], d["connect"] = list(self.listen), list(self.connect)
        return d

    @classmethod
    def from_dict(cls, values: dict, where: str = "config") -> "RunConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ConfigError(f"{where}: unknown setting(s) {unknown}; known settings: {sorted(names)}")
        values = dict(values)
        if "lease" in values and isinstance(values["lease"], dict):
            lease_names = {f.name for f in dataclasses.fields(LeasePolicy)}
            bad = sorted(set(values["lease"]) - lease_names)
            if bad:
                raise ConfigError(f"{where}: unknown lease setting(s) {bad}; known: {sorted(lease_names)}")
            values["lease"] = LeasePolicy(**values["lease"])
        for key in ("listen", "connect"):
            if key in values:
                values[key] = tuple(values[key])
        try:
            return cls(**values)
        except TypeError as e:
            raise ConfigError(f"{where}: {e}") from None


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
