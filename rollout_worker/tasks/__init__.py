"""The task registry: spec -> Task, refusing what this worker cannot run."""
from __future__ import annotations

from .base import SimResult, Task, TaskSpecError


def _registry() -> dict[str, type[Task]]:
    # Imported lazily so a spec error is cheap and a missing optional task does not break the rest.
    from .car import CarTask
    from .quadratic import QuadraticTask
    from .quadrotor import QuadrotorTask

    return {t.name: t for t in (CarTask, QuadrotorTask, QuadraticTask)}


TASK_NAMES = ("car", "quadrotor", "quadratic")


def make_task(spec) -> Task:
    """Build the task a spec describes, or raise TaskSpecError saying what is wrong."""
    if not isinstance(spec, dict):
        raise TaskSpecError(f"a task spec must be a mapping, got {type(spec).__name__}")
    name, version = spec.get("name"), spec.get("version")
    reg = _registry()
    if name not in reg:
        raise TaskSpecError(f"unknown task {name!r}; this worker runs {sorted(reg)}")
    cls = reg[name]
    if version != cls.version:
        raise TaskSpecError(
            f"task {name!r} version {version!r} is not supported by this worker (it runs version {cls.version}); "
            "upgrade the worker or the coordinator so both speak the same task version"
        )
    extra = sorted(set(spec) - {"name", "version", "params"})
    if extra:
        raise TaskSpecError(f"task spec has unknown top-level field(s) {extra}")
    return cls.from_spec(spec)


def default_task(name: str) -> Task:
    reg = _registry()
    if name not in reg:
        raise TaskSpecError(f"unknown task {name!r}; choose one of {sorted(reg)}")
    return reg[name]()


__all__ = ["SimResult", "Task", "TaskSpecError", "make_task", "default_task", "TASK_NAMES"]
