"""The live terminal view of a run: one row per iteration and a line for the batch being collected."""
from __future__ import annotations

import threading
import time

from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

MAX_ROWS = 20
# What the in-run bound is, wherever a person reads it (the full note: coordinator/progress.py INRUN_NOTE).
INRUN_WHAT = ("the paper's eq. 5 on the data that chose the policy: not a guarantee, and not robust to lies, "
              "as training samples may hold lies no audit caught")


def fmt(value, spec: str = ".4g") -> str:
    return "undefined" if value is None else format(value, spec)


def bound_text(value: float | None, trivial: float, reason: str | None = None, spec: str = ".4g", *, why: bool = True) -> str:
    """A bound as a person should read it. At or above the trivial bound (b for cost, 1 for a
    probability) it says nothing the task's declaration did not: "vacuous", never a number beyond b.
    Undefined (the policy left the bound's domain) comes with its reason unless why=False."""
    if value is None:
        return f"undefined ({reason})" if why and reason else "undefined"
    if value >= trivial:
        return f"vacuous (>= {trivial:g})"
    return format(value, spec)


def bound_claim(value: float | None, trivial: float, reason: str | None = None, spec: str = ".4g", *, why: bool = True) -> str:
    """A bound after its quantity: "<= 4.493", but "vacuous (>= 20)" or "undefined", never "<= vacuous"."""
    text = bound_text(value, trivial, reason, spec, why=why)
    return f"<= {text}" if value is not None and value < trivial else text


def progress_line(r: dict) -> str:
    """One progress record on one line: what `watch` prints per iteration."""
    b, trivial = r["bound"], r.get("b", float("inf"))
    reason = b.get("undefined_reason")
    line = (
        f"{r['run']} it {r['iteration']}: cost {r['cost']['mean']:.4g}, collisions {100 * r['collision_rate']:.1f}%, "
        f"in-run bound (not a guarantee, not robust to lies): cost {bound_claim(b['cost'], trivial, why=False)}, P(collision) {bound_claim(b['collision'], 1.0, why=False)}; "
        f"{r['workers']} workers, {fmt(r.get('rollouts_per_s'), '.0f')} rollouts/s"
    )
    return line + (f" (bound undefined: {reason})" if reason and (b["cost"] is None or b["collision"] is None) else "")


def progress_table(rows: list[dict], title: str = "") -> Table:
    t = Table(title=title, expand=False, header_style="bold")
    for col, justify in (
        ("it", "right"), ("cost (mean)", "right"), ("collisions", "right"), ("in-run bound: cost", "right"),
        ("in-run bound: P(collision)", "right"), ("predicted", "right"), ("workers", "right"), ("rollouts/s", "right"),
    ):
        t.add_column(col, justify=justify)
    reason = None
    for r in rows[-MAX_ROWS:]:
        b, trivial = r["bound"], r.get("b", float("inf"))
        undefined = b["cost"] is None or b["collision"] is None
        reason = b.get("undefined_reason") if undefined else reason
        t.add_row(
            str(r["iteration"]), fmt(r["cost"]["mean"]), f"{100 * r['collision_rate']:.1f}%",
            bound_text(b["cost"], trivial, why=False), bound_text(b["collision"], 1.0, why=False),
            bound_text(r.get("predicted_bound"), trivial, why=False), str(r["workers"]), fmt(r.get("rollouts_per_s"), ".0f"),
        )
    # Said under the table, not per row: the columns name the bound, the caption what it is worth.
    t.caption = f"in-run bound: {INRUN_WHAT}" + (f"; undefined: {reason}" if reason else "")
    return t


def starting_line(elapsed: float, tokens: int) -> str:
    """What a run that has no result yet is doing, with the time it has taken: on a host whose numba
    cache is empty the workers compile its task's kernels first, part by part side by side, and load
    each other's (measured, car: about 4 s on a 2-core machine, minutes on a loaded one), and a
    silent terminal read as a hang."""
    who = f"{tokens} worker(s) on the bus" if tokens else "no worker on the bus yet"
    return (f"starting, {elapsed:.0f} s: waiting for the first results ({who}); a first run on a host compiles its "
            f"kernels first (5-10 s, cached after; props-worker --warm-cache does it ahead)")


class RunDisplay:
    """Renders progress records as they come and polls the coordinator for the batch in flight."""

    def __init__(self, console: Console | None = None) -> None:
        self.console = console or Console()
        self.rows: list[dict] = []
        self.coordinator = None
        self._live: Live | None = None
        self._stop = threading.Event()
        self._t0 = time.monotonic()

    def on_progress(self, record: dict) -> None:
        self.rows.append(record)
        self._refresh()

    def _batch_line(self) -> Text:
        c = self.coordinator
        if c is None or c.phase == "starting" or (not self.rows and not c.current.book.n_filled):
            return Text(starting_line(time.monotonic() - self._t0, len(c.workers) if c else 0), style="dim")
        cur = c.current
        if c.phase == "finished":
            return Text("run finished", style="green")
        n, m = cur.book.n_filled, cur.book.M
        bar = "#" * int(30 * n / m) + "-" * (30 - int(30 * n / m))
        return Text(f"iteration {cur.it}: [{bar}] {n}/{m} samples, {len(c.workers)} workers, phase {c.phase}", style="cyan")

    def _render(self):
        title = f"PROPS run {self.coordinator.config.run_id}" if self.coordinator else "PROPS"
        return Group(progress_table(self.rows, title), self._batch_line())

    def _refresh(self) -> None:
        if self._live is not None:
            self._live.update(self._render())

    def __enter__(self) -> "RunDisplay":
        self._live = Live(self._render(), console=self.console, refresh_per_second=4, transient=False)
        self._live.__enter__()
        threading.Thread(target=self._poll, daemon=True).start()
        return self

    def _poll(self) -> None:
        while not self._stop.wait(0.25):
            self._refresh()

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._refresh()
        self._live.__exit__(*exc)
        self._live = None
