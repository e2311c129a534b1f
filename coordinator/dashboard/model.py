"""What the dashboard knows of every run: progress rows by iteration, latest status, event counts,
the certificate and an ETA. Plain data behind one lock; no bus, no web server (both feed it).

A run is learnt from the bus (progress, events and status records, which protocol/records.py
decodes) and from its run directory (the same records in progress.jsonl and events.jsonl, with
config.json, final_policy.json and certificate.json). Both give the same record for an iteration;
the later one (by its `time`) wins, so a resumed run's recomputed iterations replace the old ones.
"""
from __future__ import annotations

import math
import threading
import time
from collections import Counter, deque

from protocol import keys, records

MAX_RUNS = 500  # a stranger publishing on ever new run ids cannot grow memory for ever
MAX_ROWS = 200_000  # per run
RECENT_EVENTS = 12
SILENT_S = 6.0  # a run on the bus whose status went unanswered this long is said to be away
ETA_WINDOW = 10  # iterations the bound's trend and the time per iteration are measured on
ETA_MIN_POINTS = 5  # defined bound values a trend needs (the first few iterations swing widely)


class BadRecord(ValueError):
    """A record that decodes but lacks what the dashboard reads (a stranger's, or another schema)."""


def _num(value, what: str, *, null: bool = False) -> float | None:
    if value is None and null:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise BadRecord(f"{what} must be a finite number, got {value!r}")
    return float(value)


def sigma_of(factor) -> list[float]:
    """Per-gain standard deviations: the diagonal factor itself, or the row norms of a Cholesky
    factor F (the diagonal of F F^T, rooted). factor: (n,) or (n, n)."""
    if factor and isinstance(factor[0], list):
        return [math.sqrt(sum(_num(v, "factor") ** 2 for v in row)) for row in factor]
    return [abs(_num(v, "factor")) for v in factor]


def row_of(rec: dict) -> dict:
    """The numbers of one progress record that the page draws, flat; None where a bound is undefined.
    Raises BadRecord for a record without them."""
    try:
        bound, cost, policy = rec["bound"], rec["cost"], rec["policy"]
        it = rec["iteration"]
        if isinstance(it, bool) or not isinstance(it, int) or it < 0:
            raise BadRecord(f"iteration must be an integer >= 0, got {it!r}")
        mu = [_num(v, "mu") for v in policy["mu"]]
        return {
            "it": it,
            "time": _num(rec["time"], "time"),
            "elapsed_s": _num(rec.get("elapsed_s"), "elapsed_s", null=True),
            "cost_mean": _num(cost["mean"], "cost.mean"),
            "cost_std": _num(cost.get("std"), "cost.std", null=True),
            "collision_rate": _num(rec["collision_rate"], "collision_rate"),
            "bound_cost": _num(bound["cost"], "bound.cost", null=True),
            "bound_collision": _num(bound["collision"], "bound.collision", null=True),
            "undefined_reason": bound.get("undefined_reason") if isinstance(bound.get("undefined_reason"), str) else None,
            "predicted": _num(rec.get("predicted_bound"), "predicted_bound", null=True),
            "mu": mu,
            "sigma": sigma_of(policy["factor"]),
            "workers": int(_num(rec.get("workers", 0), "workers")),
            "tokens": int(_num(rec.get("tokens", 0), "tokens")),
            "rollouts_per_s": _num(rec.get("rollouts_per_s"), "rollouts_per_s", null=True),
            "batch_wall_s": _num(rec.get("batch_wall_s"), "batch_wall_s", null=True),
        }
    except (KeyError, TypeError, AttributeError, IndexError) as e:
        raise BadRecord(f"progress record without {e}") from None


def _trend(its: list[int], values: list[float]) -> float:
    """Least-squares slope of values over iterations."""
    n = len(its)
    mx, my = sum(its) / n, sum(values) / n
    sxx = sum((x - mx) ** 2 for x in its)
    return sum((x - mx) * (y - my) for x, y in zip(its, values)) / sxx if sxx > 0 else 0.0


def seconds_per_iteration(rows: list[dict]) -> float | None:
    """From the elapsed time over the last ETA_WINDOW iterations (what an iteration really takes,
    update included); the last batch's wall time when there is only one record."""
    recent = [r for r in rows[-(ETA_WINDOW + 1):] if r["elapsed_s"] is not None]
    if len(recent) >= 2 and recent[-1]["it"] > recent[0]["it"]:
        span = recent[-1]["elapsed_s"] - recent[0]["elapsed_s"]
        if span > 0:
            return span / (recent[-1]["it"] - recent[0]["it"])
    last = rows[-1]["batch_wall_s"] if rows else None
    return last if last and last > 0 else None


def eta(rows: list[dict], thresholds: dict) -> dict:
    """How far the stopping rule is, as far as it can be estimated: {iterations, seconds, by, text}.

    Each rule gives its own estimate of the iterations left: max_iterations exactly; a bound's
    threshold from the bound's recent trend (a least-squares line over the last ETA_WINDOW defined
    values), only while that trend goes down. The run stops at the first rule that fires, so the
    smallest estimate is shown, with the rule it comes from (`by`). rows: sorted by iteration."""
    if not rows:
        return {"iterations": None, "seconds": None, "by": None, "text": "no iteration yet"}
    last = rows[-1]
    done = last["it"] + 1
    per_it = seconds_per_iteration(rows)
    candidates = []
    max_it = thresholds.get("max_iterations")
    if isinstance(max_it, int) and not isinstance(max_it, bool):
        candidates.append((max(0, max_it - done), "max_iterations", f"{max(0, max_it - done)} of {max_it} iterations left"))
    for key, name, label in (("bound_cost", "bound_threshold", "cost bound"), ("bound_collision", "collision_threshold", "collision bound")):
        threshold = thresholds.get(name)
        if threshold is None:
            continue
        recent = [(r["it"], r[key]) for r in rows[-ETA_WINDOW:] if r[key] is not None]
        if len(recent) < ETA_MIN_POINTS:
            continue
        slope = _trend([i for i, _ in recent], [v for _, v in recent])
        now = recent[-1][1]
        if now <= threshold:
            continue  # fires at once (or, if undefined meanwhile, at its next defined value)
        if slope < 0:
            left = math.ceil((now - threshold) / -slope)
            candidates.append((left, name, f"{label} {now:.4g} -> {threshold:g}, trend {slope:.3g}/iteration"))
    if not candidates:
        return {"iterations": None, "seconds": None, "by": None,
                "text": "not estimable: no iteration limit and no bound going down to its threshold"}
    left, by, why = min(candidates)
    seconds = left * per_it if per_it is not None else None
    return {"iterations": left, "seconds": seconds, "by": by, "per_iteration_s": per_it,
            "text": f"{_duration(seconds)}, {left} iterations ({by}: {why})" if seconds is not None else f"{left} iterations ({by}: {why})"}


def _duration(s: float | None) -> str:
    if s is None:
        return "?"
    s = round(s)
    if s < 90:
        return f"{s} s"
    if s < 5400:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {(s % 3600) // 60:02d} min"


def _event_summary(rec: dict) -> str:
    d = rec.get("detail") if isinstance(rec.get("detail"), dict) else {}
    kind = rec.get("event")
    if kind in ("worker_joined", "worker_left", "worker_quarantined"):
        return str(d.get("worker", ""))
    if kind == "lease_expired":
        return f"lease {d.get('lease')} of {d.get('worker')} [{d.get('start')}, {d.get('stop')})"
    if kind == "input_rejected":
        return ", ".join(f"{k} x{v}" for k, v in (d.get("counts") or {}).items())
    if kind == "stop_requested":
        return f"by {d.get('by')}" + (f": {d.get('reason')}" if d.get("reason") else "")
    if kind == "run_finished":
        return ", ".join(k for k, v in (d.get("reasons") or {}).items() if v)
    if kind == "rewound":
        return (f"back to iteration {rec.get('iteration')} (rev {d.get('rev')}) past {', '.join(d.get('workers') or [])}: "
                f"iterations from {d.get('abandoned')} drawn again")
    if kind == "rewind_impossible":
        return f"{', '.join(d.get('workers') or [])}: {d.get('why', '')}"
    return ""


class RunView:
    """One run: its progress rows by iteration (and the raw records), latest status, events, certificate."""

    def __init__(self, run: str) -> None:
        self.run = run
        self.records: dict[int, dict] = {}  # iteration -> raw progress record
        self.rows: dict[int, dict] = {}  # iteration -> row_of(record)
        self.status: dict | None = None
        self.status_at = 0.0  # time.monotonic() of the last status reply
        self.on_bus = False  # seen on the bus at least once
        self.config: dict = {}
        self.run_dir: str | None = None
        self.events: Counter = Counter()
        self.recent: deque = deque(maxlen=RECENT_EVENTS)
        self._seen_events: set = set()
        self.certificate: dict | None = None
        self.finished: dict | None = None  # {rule: fired} once the run finished
        self.version = 0  # bumped on every change: the page asks again
        self.epoch = 0  # bumped when an iteration already shown changed: the page reloads it all
        self.top = -1  # the last iteration received (none is ever removed): the index reads it each second
        self._best: tuple[int, dict] = (-1, {})  # (version, best bounds): recomputed only after a change

    def add_progress(self, rec: dict) -> bool:
        row = row_of(rec)
        it, rev = row["it"], rec.get("rev", 0)
        if any(r.get("rev", 0) > rev and i <= it for i, r in self.records.items()):
            return False  # superseded already: the run rewound past it (protocol.records.standing)
        stale = [i for i, r in self.records.items() if i >= it and r.get("rev", 0) < rev]
        for i in stale:  # ... and this record supersedes them
            del self.records[i], self.rows[i]
        if stale:
            self.epoch += 1
        old = self.records.get(it)
        if old is not None and (old == rec or old.get("time", 0) > rec["time"]):
            return False
        if old is None and len(self.rows) >= MAX_ROWS:
            return False
        if old is not None or (self.rows and it < max(self.rows)):
            self.epoch += 1  # a replaced or late iteration: the page's incremental copy is stale
        self.records[it], self.rows[it] = rec, row
        self.top = max(self.top, it)
        self.version += 1
        return True

    def add_event(self, rec: dict) -> bool:
        tag = (rec.get("time"), rec.get("event"), rec.get("iteration"))
        if tag in self._seen_events:
            return False  # the same event from the bus and from events.jsonl
        self._seen_events.add(tag)
        kind = rec.get("event")
        self.events[str(kind)] += 1
        self.recent.append({"event": kind, "iteration": rec.get("iteration"), "time": rec.get("time"), "text": _event_summary(rec)})
        detail = rec.get("detail") if isinstance(rec.get("detail"), dict) else {}
        if kind == "certified" and isinstance(detail.get("certificate"), dict):
            self.certificate = detail["certificate"]
        elif kind == "run_finished":
            self.finished = detail.get("reasons") if isinstance(detail.get("reasons"), dict) else {}
        elif kind == "run_started" and isinstance(detail.get("config"), dict):
            self.config = {**detail["config"], **self.config}
        self.version += 1
        return True

    def set_status(self, rec: dict, now: float) -> None:
        self.status, self.status_at, self.on_bus = rec, now, True
        if isinstance(rec.get("config"), dict):
            self.config = rec["config"]
        if isinstance(rec.get("progress"), dict):
            try:
                self.add_progress(rec["progress"])
            except BadRecord:
                pass
        if rec.get("state") == "finished" and self.finished is None:
            self.finished = rec.get("stopped_by") or {}
        self.version += 1

    # ---- what the page reads ----------------------------------------------------------------------
    def sorted_rows(self) -> list[dict]:
        return [self.rows[i] for i in sorted(self.rows)]

    def state(self, now: float, bus_state: str = "off") -> tuple[str, str]:
        """(state, a sentence): finished, running (with the coordinator's phase), or, with the
        coordinator gone, away (it answered on the bus, and no longer does) or stopped (a run
        directory of a run that did not finish and is not on the bus: killed, or interrupted).
        Only a running run has an ETA and live workers."""
        if self.finished is not None:
            rules = ", ".join(k for k, v in self.finished.items() if v) or "stopped"
            return "finished", f"finished ({rules})"
        if self.status is not None and now - self.status_at <= SILENT_S:
            phase = self.status.get("state")
            collected = self.batch_in_flight()
            batch = f", batch {self.status.get('iteration')}: {collected}/{self.config.get('M')} samples" if collected is not None else ""
            return "running", f"running ({phase}{batch})"
        resume = f"props-coord start --resume {self.run_dir or 'RUN_DIR'} continues it"
        if self.on_bus:
            return "away", f"coordinator gone: no status reply for {now - self.status_at:.0f} s (killed, or unreachable); {resume}"
        last = f" after iteration {self.top}" if self.top >= 0 else ""
        if bus_state == "connected":
            return "stopped", f"coordinator gone{last}: not on the bus and not finished (killed, or interrupted); {resume}"
        return "stopped", (f"coordinator not seen{last}: not finished, and the dashboard reaches no bus now (killed, interrupted, "
                           f"or on a bus it cannot see); {resume}")

    def batch_in_flight(self) -> int | None:
        """Samples in of the batch being collected, when the last status reply is about a batch after
        the last progress record (a status is polled, progress pushed: a fast run outruns the poll)."""
        status = self.status or {}
        it, collected = status.get("iteration"), status.get("collected")
        if status.get("state") != "collect" or not isinstance(it, int) or not isinstance(collected, int):
            return None
        return collected if it > max(self.rows, default=-1) else None

    def thresholds(self) -> dict:
        cfg = self.config or {}
        return {k: cfg.get(k) for k in ("bound_threshold", "collision_threshold", "max_iterations")}

    def best(self) -> dict:
        """The lowest in-run bound (eq. 5) on cost and on P(collision) the run has published, each with
        its iteration (None while every one is undefined): not a certificate, and no claim."""
        if self._best[0] != self.version:
            found = {}
            for key in ("bound_cost", "bound_collision"):
                its = [i for i, r in self.rows.items() if r[key] is not None]
                if its:
                    it = min(its, key=lambda i: (self.rows[i][key], i))
                    found[key] = {"value": self.rows[it][key], "it": it}
                else:
                    found[key] = None
            self._best = (self.version, found)
        return self._best[1]

    def brief(self, now: float, bus_state: str = "off") -> dict:
        """What the index shows of a run, in time independent of its length (it is asked for every
        run each second)."""
        last = self.records.get(self.top, {})
        state, text = self.state(now, bus_state)
        return {
            "run": self.run,
            "task": last.get("task") or self.config.get("task"),
            "algorithm": last.get("algorithm") or self.config.get("algorithm"),
            "M": last.get("M") or self.config.get("M"),
            "b": last.get("b"),
            "state": state,
            "state_text": text,
            "source": "+".join(s for s, on in (("bus", self.on_bus), ("dir", self.run_dir is not None)) if on) or "bus",
            "run_dir": self.run_dir,
            "iterations": len(self.rows),
            "max_iterations": self.thresholds()["max_iterations"],
            "last_time": last.get("time"),
            "latest": self.rows.get(self.top),
            "best": self.best(),
            "certified": self.certificate is not None,
            "version": self.version,
            "epoch": self.epoch,
        }

    def summary(self, now: float, bus_state: str = "off") -> dict:
        rows = self.sorted_rows()
        last = self.records.get(self.top, {})
        state, text = self.state(now, bus_state)
        status = self.status or {}
        # The status reply is newer than the last progress record for refusals and workers.
        rejected = status.get("rejected") if state == "running" and isinstance(status.get("rejected"), dict) else last.get("rejected", {})
        first = self.records[min(self.records)] if self.records else {}
        return {
            "run": self.run,
            "task": last.get("task") or self.config.get("task"),
            "algorithm": last.get("algorithm") or self.config.get("algorithm"),
            "M": last.get("M") or self.config.get("M"),
            "L": last.get("L") or self.config.get("L"),
            "delta": last.get("delta") or self.config.get("delta"),
            "b": last.get("b"),
            "gain_names": (last.get("policy") or {}).get("gain_names", []),
            "state": state,
            "state_text": text,
            "source": "+".join(s for s, on in (("bus", self.on_bus), ("dir", self.run_dir is not None)) if on) or "bus",
            "run_dir": self.run_dir,
            "iterations": len(rows),
            "first_time": first.get("time"),
            "last_time": last.get("time"),
            "latest": rows[-1] if rows else None,
            "leases": last.get("leases", {}),
            "rejected": rejected,
            "audited": last.get("audited"),
            "quarantined": last.get("quarantined", []),
            "workers_now": status.get("workers") if state == "running" else None,
            "collected": self.batch_in_flight() if state == "running" else None,
            "events": dict(self.events),
            "recent_events": list(self.recent),
            "certificate": self.certificate,
            "thresholds": self.thresholds(),
            "stopped_by": self.finished,
            # A stop asked of a live run (by whom, why): it ends at its next iteration boundary.
            "stop_requested": status.get("stop_requested") if state == "running" else None,
            "best": self.best(),
            "eta": eta(rows, self.thresholds()) if state == "running" else None,  # no coordinator, no ETA
            "version": self.version,
            "epoch": self.epoch,
        }


class Board:
    """Every run the dashboard has seen, behind one lock (zenoh threads, the directory scanner and
    the web server's handlers all call it)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.runs: dict[str, RunView] = {}
        self.unreadable = 0  # records on our keys that did not decode (a stranger's bytes)
        self.last_unreadable = ""
        self.bus: dict = {"state": "off", "text": "no bus"}
        self.runs_dir: str | None = None

    def _view(self, run: str) -> RunView | None:
        view = self.runs.get(run)
        if view is None:
            if len(self.runs) >= MAX_RUNS:
                return None
            view = self.runs[run] = RunView(keys.check_id(run, "run id"))
        return view

    def _bad(self, error: Exception) -> None:
        self.unreadable += 1
        self.last_unreadable = str(error)[:200]

    def add_record(self, raw: bytes | dict, key: str | None = None) -> None:
        """One progress or event record: bytes from the bus (`key`: the key it came on), or a dict
        read from a run directory (no key)."""
        with self.lock:
            try:
                rec = raw if isinstance(raw, dict) else records.decode_record(raw)
                if key is not None and keys.run_of(key) != rec.get("run"):
                    raise BadRecord(f"a record of run {rec.get('run')!r} on {key}")
                view = self._view(rec.get("run"))
                if view is None:
                    return
                if key is not None:
                    view.on_bus = True
                if rec["schema"] == records.PROGRESS:
                    view.add_progress(rec)
                elif rec["schema"] == records.EVENT:
                    view.add_event(rec)
            except (ValueError, KeyError, TypeError) as e:  # ProtocolError and BadRecord are ValueErrors
                self._bad(e)

    def add_status(self, raw: bytes, now: float | None = None) -> None:
        with self.lock:
            try:
                rec = records.decode_record(raw, records.STATUS)
                view = self._view(rec.get("run"))
                if view is not None:
                    view.set_status(rec, time.monotonic() if now is None else now)
            except (ValueError, KeyError, TypeError) as e:
                self._bad(e)

    def add_directory(self, run: str, run_dir: str, config: dict, certificate: dict | None, final: dict | None) -> None:
        with self.lock:
            view = self._view(run)
            if view is None:
                return
            changed = view.run_dir != run_dir or (certificate is not None and view.certificate is None) or (
                final is not None and view.finished is None)
            view.run_dir = run_dir
            view.config = {**config, **view.config}
            if certificate is not None and view.certificate is None:
                view.certificate = certificate
            if final is not None and view.finished is None:
                view.finished = final.get("stopped_by") or {}
            if changed:
                view.version += 1

    def set_bus(self, state: str, text: str) -> None:
        with self.lock:
            self.bus = {"state": state, "text": text}

    # ---- what the web server answers --------------------------------------------------------------
    def overview(self) -> dict:
        """Every run in brief (what the page polls each second: a run directory of hundreds of
        finished runs stays a small answer); detail() has the rest."""
        now = time.monotonic()
        with self.lock:
            runs = [v.brief(now, self.bus["state"]) for v in self.runs.values()]
            order = {"running": 0, "away": 1, "stopped": 2, "finished": 3}
            runs.sort(key=lambda s: (order[s["state"]], -(s["last_time"] or 0)))
            return {"bus": dict(self.bus), "runs_dir": self.runs_dir, "unreadable": self.unreadable,
                    "last_unreadable": self.last_unreadable, "runs": runs, "time": time.time()}

    def detail(self, run: str, since: int = 0, epoch: int | None = -1) -> dict | None:
        """A run's summary and its rows from iteration `since` on (all of them when `epoch` is not
        the run's: the page's copy is stale)."""
        now = time.monotonic()
        with self.lock:
            view = self.runs.get(run)
            if view is None:
                return None
            full = epoch != view.epoch
            rows = [view.rows[i] for i in sorted(view.rows) if full or i >= since]
            return {"summary": view.summary(now, self.bus["state"]), "rows": rows, "full": full, "bus": dict(self.bus)}

    def progress(self, run: str) -> list[dict] | None:
        """The raw progress records, by iteration: what the run directory's progress.jsonl holds."""
        with self.lock:
            view = self.runs.get(run)
            return None if view is None else [view.records[i] for i in sorted(view.records)]
