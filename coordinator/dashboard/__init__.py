"""`props-coord dashboard`: a local web site of the runs on the bus, live, and in run directories:
an index of runs (status, task, algorithm, best in-run bound, certificate; filter, select), a page
per run at /runs/<run>, and two or more runs overlaid at /compare?runs=A,B.

Pieces: model.py (the Board: rows by iteration, status, events, certificate, ETA, best bound; plain
data), feed.py (the bus, through protocol/bus.py's verbs, and run directories fill it), server.py
(Starlette on uvicorn: the pages and JSON), static/ (one page for every view, its script and uPlot,
vendored: the page needs no network at run time).

Why Starlette + uvicorn + a vendored uPlot, installed by the `dashboard` extra only (workers never
import this package). Measured for this choice (wheels from PyPI, their own dependencies that this
project does not already have, Python 3.11):

| option | what it adds | how the page updates | fit |
|---|---|---|---|
| Starlette + uvicorn + uPlot | 6 pure-Python wheels, ~0.5 MB (starlette 81 KB, uvicorn 90 KB, anyio, h11, click, idna); uPlot 1.6.32 is one 51 KB script (MIT), checked in | the page polls `/api/runs` every second and asks a run for its rows since the last iteration it has | the server is 100 lines; the data model is plain Python, testable without a browser; JSON endpoints any tool can read |
| Bokeh server | bokeh 6.4 MB + tornado, narwhals, xyzservices (~8 MB) | a websocket per page synchronises Bokeh documents; updates from the zenoh threads go through `doc.add_next_tick_callback` per session | models, not a JSON API; its own tornado loop and session life cycle to manage |
| Dash | dash 9.4 MB + plotly 9.7 MB + Flask, requests, ... (~21 MB, 19 packages) | `dcc.Interval` triggers server callbacks that return whole figures | the heaviest round trip per update; Flask app with a callback graph for what is one JSON poll |
| Panel | panel 30 MB + bokeh + pandas 12 MB + param, ... (~55 MB, 18 packages) | on Bokeh's websocket | a notebook/app framework, far beyond one page |

uPlot draws thousands of points per series in a canvas in about a millisecond, supports gaps
(null), dashed and point-only series and two y axes, which is all the page needs (a bound drawn as a
gap where undefined, and as a hollow marker at its trivial value where vacuous, as coordinator/plots.py
does).
"""
