"""The live terminal view of a run: one row per iteration and a line for the batch being collected."""
from __future__ import annotations

import threading

from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

MAX_ROWS = 20


def fmt(value, spec: str = ".4g") -> str:
    return "undefined" if value is None else format(value, spec)


def progress_table(rows: list[dict], title: str = "") -> Table:
    t = Table(title=title, expand=False, header_style="bold")
    for col, justify in (
        ("it", "right"), ("cost (mean)", "right"), ("collisions", "right"), ("bound: cost", "right"),
        ("bound: P(collision)", "right"), ("predicted", "right"), ("workers", "right"), ("rollouts/s", "right"),
    ):
        t.add_column(col, justify=justify)
    for r in rows[-MAX_ROWS:]:
        b = r["bound"]
        t.add_row(
            str(r["iteration"]), fmt(r["cost"]["mean"]), f"{100 * r['collision_rate']:.1f}%", fmt(b["cost"]),
            fmt(b["collision"]), fmt(r.get("predicted_bound")), str(r["workers"]), fmt(r.get("rollouts_per_s"), ".0f"),
        )
    return t


class RunDisplay:
    """Renders progress records as they come and polls the coordinator for the batch in flight."""

    def __init__(self, console: Console | None = None) -> None:
        self.console = console or Console()
        self.rows: list[dict] = []
        self.coordinator = None
        self._live: Live | None = None
        self._stop = threading.Event()

    def on_progress(self, record: dict) -> None:
        self.rows.append(record)
        self._refresh()

    def _batch_line(self) -> Text:
        c = self.coordinator
        cur = getattr(c, "current", None) if c else None
        if cur is None:
            return Text("waiting for workers...", style="dim")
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
