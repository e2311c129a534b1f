"""`props-coord status`, `watch` and `dashboard`: the runs on the bus, read from any host that reaches a router."""
from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape

from ..display import bound_text, progress_line
from . import options as o
from .common import app, client, console, err_console, fail, stop_on_sigterm


@app.command()
def status(
    connect: o.Connect = None, run: o.RunFilter = "", as_json: o.Json = False,
    timeout: Annotated[float, typer.Option(metavar="S", help="Seconds to wait for answers.")] = 3.0,
    zenoh_config: o.ZenohConfig = None,
) -> None:
    """Ask the coordinators on the bus for their run's state, settings and latest progress."""
    from protocol import bus, keys
    from protocol.records import decode_record

    key = keys.RunKeys(run).status if run else keys.ALL_STATUS
    with client(connect, zenoh_config, give_up_s=timeout) as session:
        records = [decode_record(payload) for payload in bus.ask_all(session, key, timeout)]
    for rec in records:
        if as_json:
            print(json.dumps(rec))
        else:
            console.print(status_line(rec))
    if not records:
        fail(f"no coordinator answered on {', '.join(connect or []) or 'the default endpoint'} within {timeout}s: "
             "is a run going (props-coord ls lists those on disk)?", 1)


def status_line(rec: dict) -> str:
    p = rec.get("progress") or {}
    bound, trivial = p.get("bound") or {}, p.get("b", float("inf"))
    reason = bound.get("undefined_reason")
    bounds = (f"in-run bound (eq. 5, not a guarantee) on cost {bound_text(bound.get('cost'), trivial, reason)}, "
              f"on P(collision) {bound_text(bound.get('collision'), 1.0, reason)}"
              if bound else "no bound yet (first batch)")
    return (f"[bold]{rec['run']}[/] {rec['config']['task']}/{rec['config']['algorithm']}: {rec['state']}, iteration {rec['iteration']}, "
            f"{rec['collected']}/{rec['config']['M']} samples, {len(rec['workers'])} workers; {bounds}")


@app.command()
def watch(
    connect: o.Connect = None, run: o.RunFilter = "", as_json: o.Json = False,
    count: Annotated[int, typer.Option(metavar="N", help="Exit after this many progress records (0: never).")] = 0,
    history: Annotated[bool, typer.Option("--history/--no-history", help="Begin with what the runs published before watch joined (iteration 0 on), or with the next record.")] = True,
    zenoh_config: o.ZenohConfig = None,
) -> None:
    """Follow the progress of runs on the bus (any run, from any host that reaches a router): one
    line per iteration, from the run's first (the coordinator keeps its records for late joiners)
    and then live, the held-out certificate, and a line when a run finishes."""
    import queue

    from protocol import bus, keys, records
    from protocol.records import decode_record

    k = keys.RunKeys(run) if run else None
    q: queue.SimpleQueue = queue.SimpleQueue()
    shown = Shown()
    with client(connect, zenoh_config) as session:
        subs = [bus.subscribe(session, key, lambda _key, payload: q.put(payload), history=history)
                for key in ((k.progress, k.events) if k else (keys.ALL_PROGRESS, keys.ALL_EVENTS))]
        try:
            while count == 0 or shown.progress < count:
                try:
                    ready = shown.take(decode_record(q.get(timeout=HOLD_S)))
                except queue.Empty:  # quiet: what was held for its progress line comes out anyway
                    ready = shown.release()
                except ValueError as e:  # a stranger's bytes on our keys: say so, keep watching
                    err_console.print(f"[yellow]ignoring an unreadable record:[/] {escape(str(e))}")
                    continue
                for rec in ready:
                    if rec.get("schema") == records.EVENT:
                        if show_event(rec, as_json) and k is not None:
                            return
                        continue
                    if as_json:
                        print(json.dumps(rec), flush=True)
                    else:
                        console.print(progress_line(rec), soft_wrap=True, highlight=False)
                    if count and shown.progress >= count:
                        return
        except KeyboardInterrupt:
            pass
        finally:
            bus.undeclare(subs)


HOLD_S = 0.5  # how long watch waits, with nothing arriving, before it shows an event held back


class Shown:
    """What watch has shown, so that each record is shown once and in the run's order. A record is
    (run, iteration, rev, kind): a run that rewound past a liar draws iterations again under a new
    rev, records that supersede the earlier ones, so they are shown too. The history and the live
    records overlap nowhere, but a coordinator resumed while watch runs publishes again the
    iterations after its checkpoint (the same numbers: a run is deterministic), and those are not
    shown twice. Progress and events come on two keys,
    so the history of one may come before the other's: a run's certificate and its end wait until
    its progress line of their iteration is shown (or HOLD_S of quiet, for a run whose line never
    comes: it ended before a watcher --no-history joined)."""

    def __init__(self) -> None:
        self.seen: set[tuple] = set()
        self.last: dict[str, int] = {}  # run -> the highest iteration of its progress lines shown
        self.held: list[dict] = []
        self.progress = 0  # progress lines shown

    def take(self, rec: dict) -> list[dict]:
        """The records to show now, in order, once `rec` arrived: none, it, and those it released."""
        from protocol import records

        run, it = rec.get("run"), rec.get("iteration")
        if rec.get("schema") == records.PROGRESS:
            ident = (run, it, rec.get("rev", 0), "progress")
        elif rec.get("schema") == records.EVENT and rec.get("event") in ("certified", "run_finished"):
            claim = ((rec.get("detail") or {}).get("certificate") or {}).get("claim")
            ident = (run, it, 0, rec["event"], claim)
        else:
            return []  # the events watch does not show (workers joining and leaving, refusals)
        if ident in self.seen:
            return []
        self.seen.add(ident)
        if ident[3] != "progress":
            if isinstance(it, int) and self.last.get(run, -1) < it:
                self.held.append(rec)
                return []
            return [rec]
        self.progress += 1
        if isinstance(it, int):
            self.last[run] = max(it, self.last.get(run, -1))
        ready = [h for h in self.held if h["run"] == run and h["iteration"] <= it]
        self.held = [h for h in self.held if not (h["run"] == run and h["iteration"] <= it)]
        return [rec, *ready]

    def release(self) -> list[dict]:
        out, self.held = self.held, []
        return out


def show_event(rec: dict, as_json: bool) -> bool:
    """Print a run's certificate or its end; True when the run finished."""
    if rec.get("event") == "certified":
        if as_json:
            print(json.dumps(rec), flush=True)
        for t in (rec.get("detail", {}).get("certificate") or {}).get("targets", []) if not as_json else []:
            console.print(f"{rec['run']} certificate ({t['target']}): {t['text']}", soft_wrap=True, highlight=False)
        return False
    if rec.get("event") != "run_finished":
        return False
    reasons = ", ".join(r for r, fired in (rec.get("detail", {}).get("reasons") or {}).items() if fired)
    if as_json:
        print(json.dumps(rec), flush=True)
    else:
        console.print(f"{rec['run']} finished after iteration {rec['iteration']} ({reasons or 'stopped'})")
    return True


@app.command(cls=o.renamed("dashboard"))
def dashboard(
    http: Annotated[str, typer.Option("--http", metavar="HOST:PORT", help="Address of the web page (http://HOST:PORT also accepted; port 0 picks a free one).")] = "127.0.0.1:8050",
    connect: o.Connect = None,
    zenoh_config: o.ZenohConfig = None,
    runs: Annotated[Optional[Path], typer.Option("--runs", metavar="DIR", help="Also show the run directories in DIR (finished runs; the history of live ones), e.g. runs.")] = None,
) -> None:
    """A local web page of every run on the bus, live: cost with the PAC and the predicted bound,
    collisions with their bound, mu and sigma of each gain, workers, rollouts/s, leases, refusals,
    the held-out certificate and the ETA to the stopping rule. Needs the extra:
    pip install 'props-zenoh[dashboard]'."""
    try:
        from ..dashboard import server
    except ImportError as e:
        if e.name not in ("starlette", "uvicorn") and not str(e.name).startswith(("starlette.", "uvicorn.")):
            raise
        fail(f"the dashboard needs its extra ({e.name.split('.')[0]} is not installed): pip install 'props-zenoh[dashboard]'")
    stop = threading.Event()
    try:
        with stop_on_sigterm(stop):
            server.serve(http, list(connect or []), zenoh_config, runs, stop=stop,
                         on_ready=lambda url: typer.echo(f"dashboard on {url} (Ctrl-C to stop)"))
    except KeyboardInterrupt:
        pass
    except (ValueError, OSError) as e:  # a bad --http, a port in use, a bad or missing --zenoh-config
        fail(str(e))


@app.command()
def stop(
    run: Annotated[str, typer.Argument(metavar="RUN", help="The run id (props-coord status lists the runs on the bus).")],
    connect: o.Connect = None, zenoh_config: o.ZenohConfig = None,
    reason: Annotated[str, typer.Option(metavar="TEXT", help="Why, for the run's events.")] = "",
    by: Annotated[str, typer.Option(metavar="ID", help="Who asks, for the run's events.")] = "operator",
    timeout: Annotated[float, typer.Option(metavar="S", help="Seconds to wait for the run's answer.")] = 5.0,
) -> None:
    """Ask a run to stop cleanly at its next iteration boundary: its final policy is written and
    certified as at any stopping rule. On the secure profile only the operator identity may
    (--zenoh-config deploy/zenoh/operator-secure.json5)."""
    from ..control import StopRefused, stop_run

    with client(connect, zenoh_config, give_up_s=timeout) as session:
        try:
            rec = stop_run(session, run, by=by, reason=reason, timeout=timeout)
        except (StopRefused, ValueError) as e:
            fail(str(e), 1)
    console.print(f"run {escape(run)} stops after iteration {rec['iteration']} (asked by {escape(by)})", highlight=False)


@app.command()
def router(listen: o.Listen = None, zenoh_config: o.ZenohConfig = None) -> None:
    """A standalone Zenoh router from this Python package (no zenohd needed), any profile, the secure
    one included (--zenoh-config deploy/zenoh/router-secure.json5). Coordinators (--connect) and
    workers join it; a coordinator can then be killed and resumed while the workers stay connected.
    Runs until Ctrl-C or SIGTERM."""
    import threading

    from ..router import serve_router

    stop = threading.Event()
    with stop_on_sigterm(stop):
        try:
            serve_router(tuple(listen or ()), zenoh_config, stop=stop, on_ready=lambda text: console.print(text, highlight=False))
        except KeyboardInterrupt:
            pass
        except (ValueError, FileNotFoundError, ConnectionError) as e:
            fail(str(e))
