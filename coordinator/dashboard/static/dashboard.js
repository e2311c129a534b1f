// The PROPS dashboard page: polls the server's JSON (coordinator/dashboard/server.py) once a second
// and draws each run with uPlot. Everything it shows is in window.PROPS_DASHBOARD (rows as received,
// and `plotted`: the arrays given to each chart), which the browser test reads.
"use strict";
(function () {
  const POLL_MS = 1000;
  const OPEN_FINISHED = 3; // finished runs shown open; older ones are one line until clicked
  const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f", "#d62728"];
  const BOUND = "#d62728", PREDICTED = "#9467bd", THRESHOLD = "#15803d", EMPIRICAL = "#1f77b4";
  const state = { polls: 0, errors: 0, lastError: null, overview: null, runs: {} };
  window.PROPS_DASHBOARD = state;

  // ---- formatting: as coordinator/display.py says it ------------------------------------------
  function g4(v) {
    return v === null || v === undefined ? "undefined" : String(parseFloat(Number(v).toPrecision(4)));
  }
  function boundText(v, trivial) {
    if (v === null || v === undefined) return "undefined";
    return v >= trivial ? `vacuous (>= ${g4(trivial)})` : g4(v);
  }
  function pct(v) {
    return v === null || v === undefined ? "undefined" : (100 * v).toFixed(1) + "%";
  }
  function boundPct(v) {
    if (v === null || v === undefined) return "undefined";
    return v >= 1 ? "vacuous (>= 1)" : pct(v);
  }
  function duration(sec) {
    const t = Math.round(sec);
    if (t < 90) return `${t} s`;
    if (t < 5400) return `${Math.floor(t / 60)} min ${String(t % 60).padStart(2, "0")} s`;
    return `${Math.floor(t / 3600)} h ${String(Math.floor((t % 3600) / 60)).padStart(2, "0")} min`;
  }
  function el(tag, attrs, text) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (text !== undefined) e.textContent = text;
    return e;
  }

  // ---- the series drawn: bounds clipped at their trivial value, vacuous as hollow markers, gaps --
  function seriesOf(run) {
    const rows = run.rows, s = run.summary, b = s.b, th = s.thresholds || {};
    const x = rows.map(q => q.it);
    const clip = (v, t) => (v === null ? null : Math.min(v, t));
    const vacuous = (v, t) => (v !== null && v >= t ? t : null);
    const level = t => x.map(() => (t === null || t === undefined ? null : t));
    const n = rows.length ? rows[rows.length - 1].mu.length : 0;
    const gains = key => Array.from({ length: n }, (_, i) => rows.map(q => (q[key][i] === undefined ? null : q[key][i])));
    return {
      cost: [x, rows.map(q => q.cost_mean), rows.map(q => clip(q.bound_cost, b)), rows.map(q => clip(q.predicted, b)),
        rows.map(q => vacuous(q.bound_cost, b)), rows.map(q => vacuous(q.predicted, b)), level(th.bound_threshold)],
      collision: [x, rows.map(q => q.collision_rate), rows.map(q => clip(q.bound_collision, 1)),
        rows.map(q => vacuous(q.bound_collision, 1)), level(th.collision_threshold)],
      throughput: [x, rows.map(q => q.rollouts_per_s), rows.map(q => q.workers)],
      mu: [x, ...gains("mu")],
      sigma: [x, ...gains("sigma")],
    };
  }

  const dots = { show: (u) => u.data[0].length <= 150, size: 4 }; // a defined value between two gaps still shows
  const line = (label, stroke, extra) => Object.assign({ label, stroke, width: 1.5, points: dots, spanGaps: false }, extra || {});
  const marker = (label, stroke) => ({ label, stroke, width: 0, paths: () => null,
    points: { show: true, size: 9, width: 1.5, stroke, fill: "#fff" } });

  function undefinedBands(run, key) {
    return [u => {
      const ctx = u.ctx, { left, top, width, height } = u.bbox;
      ctx.save();
      ctx.fillStyle = "rgba(150,150,150,0.22)";
      for (const q of run.rows) {
        if (q[key] !== null) continue;
        const a = Math.max(left, u.valToPos(q.it - 0.5, "x", true)), z = Math.min(left + width, u.valToPos(q.it + 0.5, "x", true));
        if (z > a) ctx.fillRect(a, top, z - a, height);
      }
      ctx.restore();
    }];
  }

  function chartSpecs(run) {
    const s = run.summary, b = s.b;
    const names = s.gain_names && s.gain_names.length ? s.gain_names : (run.rows.length ? run.rows[0].mu.map((_, i) => `gain ${i}`) : []);
    const gainSeries = names.map((g, i) => line(g, COLORS[i % COLORS.length]));
    const xAxis = { label: "iteration", size: 34, labelSize: 16 };
    const d = s.delta;
    return {
      cost: {
        title: `Cost (b = ${g4(b)})`,
        series: [{ label: "iteration" }, line("empirical (batch mean)", EMPIRICAL), line(`PAC bound (delta/2 = ${g4(d / 2)})`, BOUND, { width: 2 }),
          line(`predicted (delta = ${g4(d)})`, PREDICTED, { dash: [6, 4] }), marker("bound vacuous (>= b)", BOUND),
          marker("predicted vacuous", PREDICTED), line("stopping threshold", THRESHOLD, { dash: [2, 3], points: { show: false } })],
        scales: { x: { time: false }, y: { range: [0, 1.05 * b] } },
        axes: [xAxis, { label: "cost", size: 46, labelSize: 16 }],
        hooks: { drawClear: undefinedBands(run, "bound_cost") },
        why: () => undefinedText(run, "bound_cost"),
      },
      collision: {
        title: "Collisions",
        series: [{ label: "iteration" }, line("rate (batch)", EMPIRICAL), line(`PAC bound on P(collision) (delta/2)`, BOUND, { width: 2 }),
          marker("bound vacuous (>= 1)", BOUND), line("stopping threshold", THRESHOLD, { dash: [2, 3], points: { show: false } })],
        scales: { x: { time: false }, y: { range: [0, 1.05] } },
        axes: [xAxis, { label: "probability", size: 46, labelSize: 16 }],
        hooks: { drawClear: undefinedBands(run, "bound_collision") },
        why: () => undefinedText(run, "bound_collision"),
      },
      throughput: {
        title: "Throughput",
        series: [{ label: "iteration" }, line("rollouts/s", EMPIRICAL), line("workers", "#ff7f0e", { scale: "w", paths: uPlot.paths.stepped({ align: 1 }) })],
        scales: { x: { time: false }, y: { range: (u, lo, hi) => [0, hi > 0 ? hi * 1.1 : 1] }, w: { range: (u, lo, hi) => [0, Math.max(1, hi) + 1] } },
        axes: [xAxis, { label: "rollouts/s", size: 46, labelSize: 16 }, { scale: "w", side: 1, label: "workers", size: 36, labelSize: 16, grid: { show: false } }],
        why: () => "",
      },
      mu: { title: "Gains: mu", series: [{ label: "iteration" }, ...gainSeries], scales: { x: { time: false } },
        axes: [xAxis, { label: "mu", size: 46, labelSize: 16 }], why: () => "" },
      sigma: { title: "Gains: sigma", series: [{ label: "iteration" }, ...gainSeries.map(g => Object.assign({}, g))],
        scales: { x: { time: false }, y: { range: (u, lo, hi) => [0, hi > 0 ? hi * 1.1 : 1] } },
        axes: [xAxis, { label: "sigma", size: 46, labelSize: 16 }], why: () => "" },
    };
  }

  function undefinedText(run, key) {
    const why = {};
    for (const q of run.rows) if (q[key] === null) (why[q.undefined_reason || "no reason given"] ||= []).push(q.it);
    return Object.entries(why).map(([r, its]) => `bound undefined at ${its.length} iteration${its.length > 1 ? "s" : ""} (gap): ${r}`).join("; ");
  }

  // ---- one run's card ---------------------------------------------------------------------------
  const TILES = [
    ["iterations", "iterations done"], ["cost_mean", "cost (batch mean)"], ["bound_cost", "PAC bound on cost"],
    ["predicted", "predicted bound"], ["collision_rate", "collision rate"], ["bound_collision", "bound on P(collision)"],
    ["workers", "workers (tokens)"], ["rollouts_per_s", "rollouts/s"], ["batch", "batch in flight"],
    ["eta", "ETA to the stopping rule", true], ["certificate", "held-out certificate", true],
  ];

  function makeCard(run) {
    const card = el("details", { class: "run", id: `run-${run.id}`, "data-run": run.id });
    const head = el("summary");
    head.append(el("h2", {}, run.id), el("span", { class: "badge" }), el("span", { class: "what muted" }));
    const tiles = el("div", { class: "tiles" });
    for (const [field, label, wide] of TILES) {
      const t = el("div", { class: "tile" + (wide ? " wide" : ""), "data-field": field });
      t.append(el("div", { class: "k" }, label), el("div", { class: "v" }, "-"));
      tiles.append(t);
    }
    const grid = el("div", { class: "grid" });
    for (const name of ["cost", "collision", "throughput", "mu", "sigma"]) {
      const box = el("div", { class: "chart", "data-chart": name, "data-points": "0" });
      box.append(el("div", { class: "plot" }), el("div", { class: "why" }));
      grid.append(box);
    }
    const side = el("div", { class: "side" });
    grid.append(side);
    card.append(head, tiles, grid);
    card.addEventListener("toggle", () => { if (card.open) draw(run); });
    run.card = card;
    run.side = side;
    return card;
  }

  function setTile(run, field, text, value, cls) {
    const v = run.card.querySelector(`.tile[data-field="${field}"] .v`);
    v.textContent = text;
    v.className = "v" + (cls ? " " + cls : "");
    if (value === undefined || value === null) v.removeAttribute("data-value");
    else v.setAttribute("data-value", typeof value === "string" ? value : JSON.stringify(value));
    v.title = text;
  }

  function label(run, field, text) {
    run.card.querySelector(`.tile[data-field="${field}"] .k`).textContent = text;
  }

  const cls = (v, t) => (v === null || v === undefined ? "undefined" : v >= t ? "vacuous" : "");

  function renderSummary(run) {
    const s = run.summary, q = s.latest, card = run.card;
    const badge = card.querySelector(".badge");
    badge.textContent = s.state_text;
    badge.setAttribute("data-state", s.state);
    card.setAttribute("data-state", s.state);
    card.querySelector(".what").textContent =
      `${s.task || "?"} / ${s.algorithm || "?"}, M = ${s.M}, L = ${s.L}, delta = ${s.delta}, b = ${g4(s.b)}; from ${s.source}` +
      (s.run_dir ? ` (${s.run_dir})` : "");
    const th = s.thresholds || {};
    if (q) {
      setTile(run, "iterations", `${q.it + 1}` + (th.max_iterations ? ` / ${th.max_iterations}` : ""), q.it + 1);
      setTile(run, "cost_mean", g4(q.cost_mean), q.cost_mean);
      setTile(run, "bound_cost", boundText(q.bound_cost, s.b), q.bound_cost, cls(q.bound_cost, s.b));
      label(run, "bound_cost", "PAC bound on cost" + (th.bound_threshold != null ? ` (stop <= ${g4(th.bound_threshold)})` : ""));
      setTile(run, "predicted", q.predicted === null ? "none" : boundText(q.predicted, s.b), q.predicted, q.predicted === null ? "" : cls(q.predicted, s.b));
      setTile(run, "collision_rate", pct(q.collision_rate), q.collision_rate);
      setTile(run, "bound_collision", boundPct(q.bound_collision), q.bound_collision, cls(q.bound_collision, 1));
      label(run, "bound_collision", "bound on P(collision)" + (th.collision_threshold != null ? ` (stop <= ${pct(th.collision_threshold)})` : ""));
      setTile(run, "workers", `${q.workers} (${q.tokens})`, q.workers);
      setTile(run, "rollouts_per_s", q.rollouts_per_s === null ? "undefined" : q.rollouts_per_s.toFixed(0), q.rollouts_per_s);
    }
    if (s.state === "running" && s.collected !== null && s.M) {
      const frac = Math.min(1, s.collected / s.M);
      const t = run.card.querySelector('.tile[data-field="batch"] .v');
      t.innerHTML = `<span class="bar"><span style="width:${(100 * frac).toFixed(0)}%"></span></span> ${s.collected}/${s.M}`;
      t.setAttribute("data-value", String(s.collected));
    } else setTile(run, "batch", s.state === "finished" ? "done" : "-", null);
    const eta = s.eta;
    const took = q && q.elapsed_s !== null ? `, ${duration(q.elapsed_s)} of search` : "";
    setTile(run, "eta", s.state === "finished" ? `done: ${s.state_text}${took}` : (eta ? eta.text : "-"), eta ? eta.by : null);
    const c = s.certificate;
    setTile(run, "certificate", c ? (c.targets || []).map(t => `${t.target}: cost <= ${g4(t.cost_bound)}, P(collision) <= ${pct(t.collision_bound)} (K = ${t.K})`).join("; ")
      : (s.state === "finished" ? "none" : "after the stopping rule"), c ? "yes" : null);
    renderSide(run);
  }

  function table(title, obj, fmt) {
    const entries = Object.entries(obj || {});
    const box = el("div");
    box.append(el("h3", {}, title));
    if (!entries.length) { box.append(el("div", { class: "muted" }, "none")); return box; }
    const t = el("table");
    for (const [k, v] of entries) {
      const tr = el("tr", { "data-key": k });
      tr.append(el("td", {}, k), el("td", { class: "n" }, fmt ? fmt(v) : String(v)));
      t.append(tr);
    }
    box.append(t);
    return box;
  }

  function renderSide(run) {
    const s = run.summary, side = run.side;
    side.replaceChildren();
    const c = s.certificate;
    if (c) {
      const box = el("div");
      box.append(el("h3", {}, `Held-out certificate (delta = ${c.delta}): holds by construction`));
      for (const t of c.targets || []) box.append(el("div", { class: "cert", "data-target": t.target }, t.text));
      side.append(box);
    }
    const two = el("div", { style: "display:grid;grid-template-columns:1fr 1fr;gap:10px" });
    const left = el("div"), right = el("div");
    left.append(table("Leases (so far)", s.leases));
    right.append(table("Refusals (so far)", s.rejected), table("Events", s.events));
    if (s.quarantined && s.quarantined.length) right.append(table("Quarantined", Object.fromEntries(s.quarantined.map(w => [w, "caught"]))));
    if (s.workers_now) left.append(table("Workers (tokens now)", Object.fromEntries(s.workers_now.map(w => [w, "alive"]))));
    two.append(left, right);
    side.append(two);
    const recent = (s.recent_events || []).slice(-5).reverse();
    if (recent.length) {
      side.append(el("h3", {}, "Latest events"));
      const t = el("table");
      for (const e of recent) {
        const tr = el("tr");
        tr.append(el("td", {}, new Date(e.time * 1000).toLocaleTimeString()), el("td", {}, e.event), el("td", {}, e.text || ""));
        t.append(tr);
      }
      side.append(t);
    }
  }

  function draw(run) {
    if (!run.card.open || !run.rows.length) return;
    const data = seriesOf(run);
    run.plotted = data;
    const specs = chartSpecs(run);
    for (const [name, spec] of Object.entries(specs)) {
      const box = run.card.querySelector(`.chart[data-chart="${name}"]`);
      const width = Math.max(260, box.clientWidth || 400);
      const series = data[name];
      const key = spec.series.map(x => x.label).join("|") + "|" + JSON.stringify(spec.scales.y && Array.isArray(spec.scales.y.range) ? spec.scales.y.range : 0);
      let chart = run.charts[name];
      if (!chart || chart._key !== key) {
        if (chart) chart.destroy();
        const plot = box.querySelector(".plot");
        plot.replaceChildren();
        chart = new uPlot({ title: spec.title, width, height: 230, series: spec.series, scales: spec.scales, axes: spec.axes,
          hooks: spec.hooks || {}, legend: { live: false }, cursor: { drag: { x: true, y: false } } }, series, plot);
        chart._key = key;
        run.charts[name] = chart;
      } else {
        chart.setData(series);
        if (Math.abs(chart.width - width) > 4) chart.setSize({ width, height: 230 });
      }
      box.setAttribute("data-points", String(series[0].length));
      box.querySelector(".why").textContent = spec.why();
    }
  }

  // ---- polling ------------------------------------------------------------------------------------
  async function getJSON(url) {
    const r = await fetch(url, { cache: "no-store" });
    if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
    return r.json();
  }

  function renderTop(ov) {
    const bus = document.getElementById("bus");
    bus.textContent = "bus: " + ov.bus.text;
    bus.setAttribute("data-state", ov.bus.state);
    document.getElementById("runs-dir").textContent = ov.runs_dir ? `run directories: ${ov.runs_dir}` : "";
    document.getElementById("unreadable").textContent = ov.unreadable ? `${ov.unreadable} unreadable records (last: ${ov.last_unreadable})` : "";
    document.getElementById("empty").style.display = ov.runs.length ? "none" : "";
  }

  async function poll() {
    try {
      const ov = await getJSON("/api/runs");
      state.overview = ov;
      renderTop(ov);
      const main = document.getElementById("runs");
      let finishedShown = 0;
      for (const s of ov.runs) {
        let run = state.runs[s.run];
        if (!run) {
          run = state.runs[s.run] = { id: s.run, rows: [], epoch: -1, version: -1, summary: s, charts: {}, plotted: null };
          makeCard(run);
          // Open: live runs, and the latest finished ones; the rest is a line to click.
          run.card.open = s.state !== "finished" || finishedShown < OPEN_FINISHED;
        }
        if (s.state === "finished") finishedShown += 1;
        main.append(run.card); // in the server's order (live first, then the latest)
        if (run.version !== s.version) {
          const since = run.rows.length ? run.rows[run.rows.length - 1].it + 1 : 0;
          const d = await getJSON(`/api/runs/${encodeURIComponent(s.run)}?since=${since}&epoch=${run.epoch}`);
          run.rows = d.full ? d.rows : run.rows.concat(d.rows);
          run.summary = d.summary;
          run.epoch = d.summary.epoch;
          run.version = d.summary.version;
        } else {
          Object.assign(run.summary, { state: s.state, state_text: s.state_text }); // e.g. "no status reply for 8 s"
        }
        renderSummary(run);
        draw(run);
      }
      state.polls += 1;
    } catch (e) {
      state.errors += 1;
      state.lastError = String(e);
      const bus = document.getElementById("bus");
      bus.textContent = "dashboard server unreachable: " + e.message;
      bus.setAttribute("data-state", "error");
    }
    setTimeout(poll, POLL_MS);
  }

  window.addEventListener("resize", () => { for (const run of Object.values(state.runs)) draw(run); });
  poll();
})();
