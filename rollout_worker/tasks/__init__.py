"""The task registry: tasks are found by name through the `props.tasks` entry points.

A distribution provides tasks by declaring, in its pyproject.toml,

    [project.entry-points."props.tasks"]
    my-robot = "my_robot.task:MyRobotTask"

so `pip install my-robot-tasks` on the coordinator's and the workers' hosts is all a new task takes
(docs/tasks.md). The built-in tasks register the same way (this project's pyproject.toml). A task
class is imported only when its task is asked for: a plugin that fails to import breaks only itself.

make_task(spec) builds what a coordinator published and refuses, with TaskSpecError, whatever this
worker cannot run exactly; a task it lacks is refused with the install command the spec's
`distribution` names.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from importlib import metadata

from .base import SimResult, Task, TaskSpecError

ENTRY_POINT_GROUP = "props.tasks"
SPEC_FIELDS = ("name", "version", "params", "distribution")


@dataclass(frozen=True)
class TaskEntry:
    """One registered task: its name, where its class lives and the distribution that provides it."""

    name: str
    target: str  # "module:Class"
    distribution: str | None
    distribution_version: str | None

    def load(self) -> type[Task]:
        try:
            cls = metadata.EntryPoint(self.name, self.target, ENTRY_POINT_GROUP).load()
        except Exception as e:  # a broken plugin: say which, and what it raised
            raise TaskSpecError(f"task {self.name!r} ({self.target}, from {self.provider}) failed to import: "
                                f"{type(e).__name__}: {e}") from None
        if not (isinstance(cls, type) and issubclass(cls, Task)) or getattr(cls, "name", None) != self.name:
            raise TaskSpecError(f"entry point {self.name!r} of {self.provider} names {self.target}, which is not a "
                                f"Task subclass with name = {self.name!r}")
        return cls

    @property
    def provider(self) -> str:
        return f"{self.distribution} {self.distribution_version}" if self.distribution else "an unnamed distribution"


@functools.cache
def _entries() -> dict[str, tuple[TaskEntry, ...]]:
    """Every task registered on this host, by name: one entry each, unless two distributions clash."""
    found: dict[str, tuple[TaskEntry, ...]] = {}
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        dist = getattr(ep, "dist", None)
        entry = TaskEntry(ep.name, ep.value, dist.metadata["Name"] if dist else None, dist.version if dist else None)
        if entry not in found.get(ep.name, ()):  # the same distribution seen twice on sys.path is one
            found[ep.name] = found.get(ep.name, ()) + (entry,)
    return found


def registry() -> dict[str, TaskEntry]:
    """The registered tasks by name (read once per process; after installing one, registry_changed())."""
    return {name: entries[0] for name, entries in _entries().items()}


def registry_changed() -> None:
    _entries.cache_clear()


def task_names() -> list[str]:
    return sorted(_entries())


def task_class(name) -> type[Task]:
    """The class registered as `name`, or TaskSpecError naming what this host has."""
    entries = _entries().get(name, ())
    if not entries:
        known = task_names() or ["no task: is props-zenoh installed (pip install -e .)?"]
        raise TaskSpecError(f"unknown task {name!r}; this host runs {', '.join(known)}")
    if len(entries) > 1:
        raise TaskSpecError(f"task {name!r} is registered by several distributions "
                            f"({', '.join(sorted(e.provider + ': ' + e.target for e in entries))}); uninstall all but one")
    return entries[0].load()


def distribution_of(name: str) -> dict | None:
    """{"name", "version"} of the distribution that provides task `name` here (published in specs)."""
    entry = registry().get(name)
    if entry is None or entry.distribution is None:
        return None
    return {"name": entry.distribution, "version": entry.distribution_version}


def published_spec(task: Task) -> dict:
    """What a coordinator publishes: the task's spec and the distribution that provides it, so that
    a worker without it can say what to install."""
    spec = task.spec
    dist = distribution_of(task.name)
    if dist is not None:
        spec["distribution"] = dist
    return spec


def _install_hint(spec: dict) -> str:
    dist = spec.get("distribution")
    if isinstance(dist, dict) and isinstance(dist.get("name"), str) and isinstance(dist.get("version"), str):
        return f"; it is provided by {dist['name']} {dist['version']}: pip install '{dist['name']}=={dist['version']}'"
    return ""


def make_task(spec) -> Task:
    """Build the task a spec describes, or raise TaskSpecError saying what is wrong (and what to install)."""
    if not isinstance(spec, dict):
        raise TaskSpecError(f"a task spec must be a mapping, got {type(spec).__name__}")
    extra = sorted(set(spec) - set(SPEC_FIELDS), key=str)
    if extra:
        raise TaskSpecError(f"task spec has unknown top-level field(s) {extra}")
    name, version = spec.get("name"), spec.get("version")
    if not isinstance(name, str) or name not in _entries():
        raise TaskSpecError(f"task {name!r} is not installed on this worker{_install_hint(spec)} "
                            f"(this worker runs {', '.join(task_names()) or 'no task'})")
    cls = task_class(name)
    if version != cls.version:
        raise TaskSpecError(
            f"task {name!r} version {version!r} is not supported by this worker (it runs version {cls.version}, "
            f"from {registry()[name].provider}){_install_hint(spec) or ''}; upgrade the worker or the coordinator "
            "so both speak the same task version"
        )
    return cls.from_spec(spec)


def default_task(name: str) -> Task:
    return task_class(name)()


__all__ = ["SimResult", "Task", "TaskSpecError", "TaskEntry", "ENTRY_POINT_GROUP", "registry", "registry_changed", "task_names",
           "task_class", "distribution_of", "published_spec", "make_task", "default_task"]
