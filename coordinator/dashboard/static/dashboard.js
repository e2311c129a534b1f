// The PROPS dashboard page: one script for three views, chosen by the path (coordinator/dashboard/server.py):
//   /                    the index of runs: filter by text and state, select runs to overlay
//   /runs/<run>          one run: tiles, its charts, leases, refusals, events, the certificate
//   /compare?runs=A,B    two or more runs on the same axes
// Options in the query, kept by every link: log=1 (log y scales), smooth=K (batch values as the mean of
// the last K; bounds are never smoothed). It polls the server's JSON once a second. What it shows is in
// window.PROPS_DASHBOARD (rows as received; `plotted`: the arrays of each chart), and each chart's box
// carries data-points, data-legend (the labels drawn) and data-xticks (the iteration axis' labels): the
// browser test reads them. A live run's page has a stop button (#stop-run, with a confirmation): the
// server asks the run over the bus, and #stop-note says what came of it (data-state requested, refused, error).
"use strict";
(function () {
  const POLL_MS = 1000;
  const LIST_EVERY = 5; // polls between two reads of the list of runs on the run and compare pages
  const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f", "#d62728"];
  const BOUND = "#d62728", PREDICTED = "#9467bd", THRESHOLD = "#15803d", EMPIRICAL = "#1f77b4", WORKERS = "#ff7f0e";
  // Iterations are integers: the x axis steps by these only (no tick at 2.5).
  const X_INCRS = [1, 2, 5, 10, 20, 25, 50, 100, 200, 250, 500, 1000, 2000, 2500, 5000, 10000, 20000, 25000, 50000, 1e5, 2e5, 5e5];
  const SMOOTHING = [0, 3, 5, 10, 25];
  const RUN_ID = /^[A-Za-z0-9_-]{1,64}$/;
  const STATE_LABEL = { running: "running", finished: "finished", away: "gone (no reply)", stopped: "gone (not finished)" };

  const route = parseRoute(location);
  const opts = { log: route.q.get("log") === "1", smooth: Math.max(0, parseInt(route.q.get("smooth"), 10) || 0) };
  const state = { view: route.view, route, opts, polls: 0, errors: 0, lastError: null, overview: null, runs: {}, plotted: {}, charts: {} };
  window.PROPS_DASHBOARD = state;

  function parseRoute(loc) {
    const q = new URLSearchParams(loc.search);
    const m = loc.pathname.match(/^\/runs\/([^/]+)\/?$/);
    if (m && RUN_ID.test(decodeURIComponent(m[1]))) return { view: "run", run: decodeURIComponent(m[1]), q };
    if (/^\/compare\/?$/.test(loc.pathname)) {
      const runs = [...new Set((q.get("runs") || "").split(",").map(s => s.trim()).filter(s => RUN_ID.test(s)))];
      return { view: "compare", runs, q };
    }
    return { view: "index", q };
  }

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
  function ago(time) {
    return time ? `${duration(Math.max(0, Date.now() / 1000 - time))} ago` : "-";
  }
  function el(tag, attrs, text) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (text !== undefined) e.textContent = text;
    return e;
  }
  function tickText(v) {
    return String(parseFloat(Number(v).toPrecision(12)));
  }

  // ---- links keep the options -----------------------------------------------------------------
  function optQuery(extra) {
    const q = new URLSearchParams(extra || {});
    if (opts.log) q.set("log", "1");
    if (opts.smooth > 1) q.set("smooth", String(opts.smooth));
    const s = q.toString().replace(/%2C/g, ",");
    return s ? "?" + s : "";
  }
  const runHref = id => `/runs/${encodeURIComponent(id)}${optQuery()}`;
  const compareHref = ids => `/compare${optQuery({ runs: ids.join(",") })}`;

  function setQuery(changes) {
    const q = new URLSearchParams(location.search);
    for (const [k, v] of Object.entries(changes)) (v === null || v === "" ? q.delete(k) : q.set(k, v));
    const s = q.toString().replace(/%2C/g, ",");
    history.replaceState(null, "", location.pathname + (s ? "?" + s : ""));
  }

  function optionControls(onChange) {
    const box = el("span", { class: "options" });
    const logLabel = el("label", { title: "log scale on the y axes (values <= 0 are not drawn; mu is signed and stays linear)" });
    const log = el("input", { type: "checkbox", id: "opt-log" });
    log.checked = opts.log;
    logLabel.append(log, " log scale");
    const smoothLabel = el("label", { title: "the batch values (cost, collision rate, rollouts/s) as the mean of the last K iterations; bounds are drawn as published" });
    const smooth = el("select", { id: "opt-smooth" });
    for (const k of SMOOTHING) {
      const o = el("option", { value: String(k) }, k > 1 ? `mean of last ${k}` : "off");
      smooth.append(o);
    }
    if (!SMOOTHING.includes(opts.smooth)) smooth.append(el("option", { value: String(opts.smooth) }, `mean of last ${opts.smooth}`));
    smooth.value = String(opts.smooth > 1 ? opts.smooth : 0);
    smoothLabel.append("smoothing ", smooth);
    log.addEventListener("change", () => { opts.log = log.checked; setQuery({ log: opts.log ? "1" : null }); onChange(); });
    smooth.addEventListener("change", () => {
      opts.smooth = parseInt(smooth.value, 10) || 0;
      setQuery({ smooth: opts.smooth > 1 ? String(opts.smooth) : null });
      onChange();
    });
    box.append(logLabel, smoothLabel);
    return box;
  }

  // ---- charts: uPlot with integer iteration ticks, legend entries for the series drawn only -------
  function smooth(values, k) {
    if (!(k > 1)) return values;
    return values.map((v, i) => {
      if (v === null) return null; // a gap stays a gap
      let sum = 0, n = 0;
      for (let j = Math.max(0, i - k + 1); j <= i; j++) if (values[j] !== null) { sum += values[j]; n += 1; }
      return sum / n;
    });
  }
  const positive = v => (v !== null && v !== undefined && v > 0 ? v : null);
  const defined = v => v !== null && v !== undefined;

  const dots = { show: u => u.data[0].length <= 150, size: 4 }; // a defined value between two gaps still shows
  const line = (stroke, extra) => Object.assign({ stroke, width: 1.5, points: dots, spanGaps: false }, extra || {});
  const marker = stroke => ({ stroke, width: 0, paths: () => null, points: { show: true, size: 9, width: 1.5, stroke, fill: "#fff" } });
  const series = (key, label, style, data) => ({ key, label, style, data });

  function xAxis(box) {
    return {
      label: "iteration", size: 34, labelSize: 16, incrs: X_INCRS, space: 40,
      values: (u, splits) => {
        const labels = splits.map(tickText);
        box.dataset.xticks = JSON.stringify(labels);
        return labels;
      },
    };
  }
  function xRange(u, lo, hi) {
    if (lo === null || hi === null) return [0, 1];
    return lo === hi ? [Math.max(0, lo - 1), hi + 1] : [lo, hi];
  }
  // y: {lo: a fixed floor (0) or null, hi: a fixed top or null, top: the largest value a bound is drawn at,
  // log: false where a log scale means nothing (mu is signed)}
  function yScale(y, log) {
    if (log) {
      return { distr: 3, log: 10, range: (u, lo, hi) => {
        const top = Math.max(y.top || 0, hi || 0);
        if (!(lo > 0) || !(top > 0)) return [0.1, 10];
        const r = uPlot.rangeLog(lo, top, 10, true);
        return r[0] < r[1] ? r : [r[0] / 10, r[1] * 10];
      } };
    }
    return { range: (u, lo, hi) => {
      if (y.lo !== null && y.lo !== undefined && y.hi) return [y.lo, y.hi];
      if (lo === null || hi === null) return [y.lo ?? 0, y.hi ?? 1];
      if (y.lo !== null && y.lo !== undefined) return [y.lo, hi > y.lo ? y.lo + (hi - y.lo) * 1.1 : y.lo + 1];
      const pad = (hi - lo) * 0.08 || Math.abs(hi) * 0.1 || 1;
      return [lo - pad, hi + pad];
    } };
  }

  // spec: {name, title, x, series: [series(...)], y, yLabel, y2 (workers), band (the row key whose undefined
  // values are grey bands), why}. Draws into holder {box, chart, key}.
  function drawChart(holder, spec) {
    const box = holder.box;
    const log = opts.log && spec.y.log !== false;
    const onLog = s => log && !(s.style && s.style.scale);
    const shown = spec.series.map(s => ({ ...s, data: onLog(s) ? s.data.map(positive) : s.data }));
    const drawn = shown.filter(s => s.data.some(defined) || (s.marks && s.marks.length));
    state.plotted[spec.name] = {
      x: spec.x, series: Object.fromEntries(shown.map(s => [s.key, s.data])), drawn: drawn.map(s => s.key),
      marks: Object.fromEntries(shown.filter(s => s.marks).map(s => [s.key, s.marks])),
      legend: drawn.map(s => s.label),
    };
    box.dataset.points = String(spec.x.length);
    box.dataset.legend = JSON.stringify(drawn.map(s => s.label));
    const notes = [];
    if (spec.why) notes.push(spec.why);
    const dropped = spec.series.some(s => onLog(s) && s.data.some(v => defined(v) && v <= 0));
    if (dropped) notes.push("values <= 0 are not drawn on a log scale");
    if (opts.log && spec.y.log === false) notes.push("signed: linear scale");
    const empty = spec.series.filter(s => !s.data.some(defined) && !(s.marks && s.marks.length) && s.emptyText).map(s => s.emptyText);
    notes.push(...empty);
    box.querySelector(".why").textContent = notes.filter(Boolean).join("; ");
    const plot = box.querySelector(".plot");
    if (!spec.x.length) {
      if (holder.chart) holder.chart.destroy();
      holder.chart = null;
      holder.key = null;
      plot.replaceChildren(el("div", { class: "muted nodata" }, `${spec.title}: no iteration yet`));
      return;
    }
    const width = Math.max(260, box.clientWidth || 400);
    const data = [spec.x, ...drawn.map(s => s.data)];
    const key = JSON.stringify([spec.title, spec.yLabel, drawn.map(s => [s.key, s.label]), log, spec.y]);
    if (!holder.chart || holder.key !== key) {
      if (holder.chart) holder.chart.destroy();
      plot.replaceChildren();
      const scales = { x: { time: false, range: xRange }, y: yScale(spec.y, log) };
      const axes = [xAxis(box), { label: spec.yLabel, size: 50, labelSize: 16 }];
      if (spec.y2) {
        scales[spec.y2.scale] = { range: (u, lo, hi) => [0, Math.max(1, hi || 0) + 1] };
        axes.push({ scale: spec.y2.scale, side: 1, label: spec.y2.label, size: 36, labelSize: 16, grid: { show: false } });
      }
      const uSeries = [{ label: "iteration" }, ...drawn.map(s => Object.assign({ label: s.label }, s.style))];
      const hooks = Object.assign({}, spec.hooks || {});
      const marked = drawn.filter(s => s.marks && s.marks.length);
      if (marked.length) hooks.draw = [u => hollowMarks(u, marked)];
      holder.chart = new uPlot({
        title: spec.title, width, height: 230, series: uSeries, scales, axes, hooks,
        legend: { live: false }, cursor: { drag: { x: true, y: false } },
      }, data, plot);
      holder.key = key;
    } else {
      holder.chart.setData(data);
      if (Math.abs(holder.chart.width - width) > 4) holder.chart.setSize({ width, height: 230 });
    }
  }

  // Vacuous bounds of overlaid runs: a hollow marker in the run's colour at its trivial value (a series
  // of its own per run would double the legend). marks: [[iteration, value], ...]
  function hollowMarks(u, marked) {
    const ctx = u.ctx;
    ctx.save();
    ctx.lineWidth = 1.5 * devicePixelRatio;
    marked.forEach((s, i) => {
      ctx.strokeStyle = s.style.stroke;
      ctx.fillStyle = "#fff";
      const radius = (3 + 2.5 * (marked.length - 1 - i)) * devicePixelRatio; // rings inside rings: each run's stays visible
      for (const [x, y] of s.marks) {
        const px = u.valToPos(x, "x", true), py = u.valToPos(y, "y", true);
        ctx.beginPath();
        ctx.arc(px, py, radius, 0, 2 * Math.PI);
        ctx.fill();
        ctx.stroke();
      }
    });
    ctx.restore();
  }

  function chartBox(name) {
    const box = el("div", { class: "chart", "data-chart": name, "data-points": "0", "data-legend": "[]" });
    box.append(el("div", { class: "plot" }), el("div", { class: "why" }));
    return box;
  }

  function undefinedBands(rows, key) {
    return [u => {
      const ctx = u.ctx, { left, top, width, height } = u.bbox;
      ctx.save();
      ctx.fillStyle = "rgba(150,150,150,0.22)";
      for (const q of rows) {
        if (q[key] !== null) continue;
        const a = Math.max(left, u.valToPos(q.it - 0.5, "x", true)), z = Math.min(left + width, u.valToPos(q.it + 0.5, "x", true));
        if (z > a) ctx.fillRect(a, top, z - a, height);
      }
      ctx.restore();
    }];
  }

  function undefinedText(rows, key) {
    const why = {};
    for (const q of rows) if (q[key] === null) (why[q.undefined_reason || "no reason given"] ||= []).push(q.it);
    return Object.entries(why).map(([r, its]) => `bound undefined at ${its.length} iteration${its.length > 1 ? "s" : ""} (gap): ${r}`).join("; ");
  }

  // ---- one run's charts ---------------------------------------------------------------------------
  function runSpecs(run) {
    const rows = run.rows, s = run.summary, b = s.b, d = s.delta, th = s.thresholds || {};
    const x = rows.map(q => q.it);
    const col = key => rows.map(q => q[key]);
    const clip = (values, t) => values.map(v => (v === null ? null : Math.min(v, t)));
    const vacuous = (values, t) => values.map(v => (v !== null && v >= t ? t : null));
    const level = t => x.map(() => (t === null || t === undefined ? null : t));
    const k = opts.smooth, mean = k > 1 ? `, mean of last ${k}` : "";
    const n = rows.length ? rows[rows.length - 1].mu.length : 0;
    const names = s.gain_names && s.gain_names.length ? s.gain_names : Array.from({ length: n }, (_, i) => `gain ${i}`);
    const gains = key => names.map((g, i) => series(g, g, line(COLORS[i % COLORS.length]), rows.map(q => (q[key][i] === undefined ? null : q[key][i]))));
    const threshold = th.bound_threshold, cthreshold = th.collision_threshold;
    return [
      { name: "cost", title: `Cost (b = ${g4(b)})`, yLabel: "cost", x, y: { lo: 0, hi: 1.05 * b, top: b },
        series: [
          series("empirical", `empirical (batch mean${mean})`, line(EMPIRICAL), smooth(col("cost_mean"), k)),
          series("bound", `in-run bound (eq. 5, delta/2 = ${g4(d / 2)})`, line(BOUND, { width: 2 }), clip(col("bound_cost"), b)),
          series("predicted", `predicted (delta = ${g4(d)})`, line(PREDICTED, { dash: [6, 4] }), clip(col("predicted"), b)),
          series("bound_vacuous", "in-run bound vacuous (>= b)", marker(BOUND), vacuous(col("bound_cost"), b)),
          series("predicted_vacuous", "predicted vacuous (>= b)", marker(PREDICTED), vacuous(col("predicted"), b)),
          series("threshold", `stopping threshold (${g4(threshold)})`, line(THRESHOLD, { dash: [2, 3], points: { show: false } }), level(threshold)),
        ],
        hooks: { drawClear: undefinedBands(rows, "bound_cost") }, why: undefinedText(rows, "bound_cost") },
      { name: "collision", title: "Collisions", yLabel: "probability", x, y: { lo: 0, hi: 1.05, top: 1 },
        series: [
          series("empirical", `rate (batch${mean})`, line(EMPIRICAL), smooth(col("collision_rate"), k)),
          series("bound", "in-run bound on P(collision) (eq. 5, delta/2)", line(BOUND, { width: 2 }), clip(col("bound_collision"), 1)),
          series("bound_vacuous", "in-run bound vacuous (>= 1)", marker(BOUND), vacuous(col("bound_collision"), 1)),
          series("threshold", `stopping threshold (${g4(cthreshold)})`, line(THRESHOLD, { dash: [2, 3], points: { show: false } }), level(cthreshold)),
        ],
        hooks: { drawClear: undefinedBands(rows, "bound_collision") }, why: undefinedText(rows, "bound_collision") },
      { name: "throughput", title: "Throughput", yLabel: "rollouts/s", x, y: { lo: 0 }, y2: { scale: "w", label: "workers" },
        series: [
          series("rollouts_per_s", `rollouts/s${mean}`, line(EMPIRICAL), smooth(col("rollouts_per_s"), k)),
          series("workers", "workers", line(WORKERS, { scale: "w", paths: uPlot.paths.stepped({ align: 1 }) }), col("workers")),
        ] },
      { name: "mu", title: "Gains: mu", yLabel: "mu", x, y: { lo: null, log: false }, series: gains("mu") },
      { name: "sigma", title: "Gains: sigma", yLabel: "sigma", x, y: { lo: 0 }, series: gains("sigma") },
    ];
  }

  // ---- the index ----------------------------------------------------------------------------------
  const COLUMNS = [["select", ""], ["run", "run"], ["state", "status"], ["task", "task"], ["algorithm", "algorithm"],
    ["iterations", "iterations"], ["certified", "held-out certificate"], ["best_cost", "best in-run bound: cost"],
    ["best_collision", "best in-run bound: P(collision)"], ["source", "from"], ["last", "last iteration"]];
  const STATE_FILTERS = [["all", "all states"], ["running", "running"], ["finished", "finished"], ["gone", "coordinator gone"]];
  const index = { rows: {}, selected: new Set() };

  function buildIndex(view) {
    const bar = el("div", { class: "toolbar" });
    const filter = el("input", { type: "search", id: "filter", placeholder: "filter: run, task, algorithm", value: route.q.get("q") || "" });
    const which = el("select", { id: "state-filter" });
    for (const [v, t] of STATE_FILTERS) which.append(el("option", { value: v }, t));
    which.value = STATE_FILTERS.some(([v]) => v === route.q.get("state")) ? route.q.get("state") : "all";
    const count = el("span", { id: "count", class: "muted" });
    const overlay = el("a", { id: "compare-selected", class: "button", "aria-disabled": "true" }, "overlay selected");
    bar.append(filter, which, count, overlay);
    const table = el("table", { id: "runs-index", class: "index" });
    const head = el("tr");
    for (const [key, title] of COLUMNS) {
      const th = el("th", { "data-col": key }, title);
      if (key === "select") {
        const all = el("input", { type: "checkbox", id: "select-all", title: "select every run shown" });
        all.addEventListener("change", () => {
          for (const [id, tr] of Object.entries(index.rows)) if (!tr.hidden) (all.checked ? index.selected.add(id) : index.selected.delete(id));
          renderIndex();
        });
        th.append(all);
      }
      head.append(th);
    }
    table.append(el("thead"), el("tbody"));
    table.tHead.append(head);
    const empty = el("p", { id: "empty", class: "muted" });
    empty.innerHTML = "No run yet: start one with <code>props-coord start</code>, or give <code>--runs DIR</code>.";
    view.append(bar, table, empty);
    const refilter = () => { setQuery({ q: filter.value.trim() || null, state: which.value === "all" ? null : which.value }); renderIndex(); };
    filter.addEventListener("input", refilter);
    which.addEventListener("change", refilter);
    index.filter = filter;
    index.which = which;
    index.count = count;
    index.overlay = overlay;
    index.table = table;
    index.empty = empty;
  }

  function cell(tr, key) {
    return tr.querySelector(`td[data-col="${key}"]`);
  }

  function indexRow(id) {
    const tr = el("tr", { "data-run": id });
    for (const [key] of COLUMNS) tr.append(el("td", { "data-col": key }));
    const box = el("input", { type: "checkbox", class: "select", "aria-label": `select ${id}` });
    box.addEventListener("change", () => { (box.checked ? index.selected.add(id) : index.selected.delete(id)); renderIndex(); });
    cell(tr, "select").append(box);
    cell(tr, "run").append(el("a", { href: runHref(id) }, id));
    cell(tr, "state").append(el("span", { class: "badge" }));
    return tr;
  }

  function matches(s, words, which) {
    const gone = s.state === "away" || s.state === "stopped";
    if (which !== "all" && !(which === "gone" ? gone : s.state === which)) return false;
    const text = `${s.run} ${s.task || ""} ${s.algorithm || ""} ${STATE_LABEL[s.state] || s.state}`.toLowerCase();
    return words.every(w => text.includes(w));
  }

  function bestText(best, trivial, fmt) {
    if (!best) return ["undefined", "undefined"];
    const text = best.value >= trivial ? `vacuous (>= ${g4(trivial)})` : fmt(best.value);
    return [`${text} (it ${best.it})`, best.value >= trivial ? "vacuous" : ""];
  }

  function setCell(tr, key, text, value, cls) {
    const td = cell(tr, key);
    td.textContent = text;
    td.className = cls || "";
    if (value === undefined || value === null) td.removeAttribute("data-value");
    else td.setAttribute("data-value", typeof value === "string" ? value : JSON.stringify(value));
  }

  function renderIndex() {
    const ov = state.overview;
    if (!ov) return;
    const tbody = index.table.tBodies[0];
    const words = index.filter.value.trim().toLowerCase().split(/\s+/).filter(Boolean);
    let shown = 0, allPicked = true;
    ov.runs.forEach((s, i) => {
      let tr = index.rows[s.run];
      if (!tr) tr = index.rows[s.run] = indexRow(s.run);
      if (tbody.children[i] !== tr) tbody.insertBefore(tr, tbody.children[i] || null); // the server's order: live first, then the latest
      tr.setAttribute("data-state", s.state);
      tr.hidden = !matches(s, words, index.which.value);
      if (!tr.hidden) {
        shown += 1;
        allPicked = allPicked && index.selected.has(s.run);
      }
      cell(tr, "select").firstChild.checked = index.selected.has(s.run);
      const badge = cell(tr, "state").firstChild;
      badge.textContent = STATE_LABEL[s.state] || s.state;
      badge.setAttribute("data-state", s.state);
      badge.title = s.state_text;
      setCell(tr, "task", s.task || "?");
      setCell(tr, "algorithm", s.algorithm || "?");
      setCell(tr, "iterations", `${s.iterations}` + (s.max_iterations ? ` / ${s.max_iterations}` : ""), s.iterations, "n");
      const best = s.best || {};
      const [costText, costCls] = bestText(best.bound_cost, s.b, g4);
      setCell(tr, "best_cost", costText, best.bound_cost ? best.bound_cost.value : null, "n " + costCls);
      const [collText, collCls] = bestText(best.bound_collision, 1, pct);
      setCell(tr, "best_collision", collText, best.bound_collision ? best.bound_collision.value : null, "n " + collCls);
      setCell(tr, "certified", s.certified ? "yes" : "no", s.certified ? "yes" : "no", s.certified ? "yes" : "no");
      setCell(tr, "source", s.source);
      cell(tr, "source").title = s.run_dir || "";
      setCell(tr, "last", ago(s.last_time), s.last_time, "n");
    });
    document.getElementById("select-all").checked = shown > 0 && allPicked;
    const known = new Set(ov.runs.map(s => s.run));
    for (const id of Object.keys(index.rows)) if (!known.has(id)) { index.rows[id].remove(); delete index.rows[id]; }
    for (const id of [...index.selected]) if (!known.has(id)) index.selected.delete(id);
    index.count.textContent = ov.runs.length ? `${shown} of ${ov.runs.length} runs shown` : "";
    const picked = ov.runs.map(s => s.run).filter(id => index.selected.has(id));
    index.overlay.textContent = `overlay selected (${picked.length})`;
    if (picked.length >= 2) {
      index.overlay.href = compareHref(picked);
      index.overlay.setAttribute("aria-disabled", "false");
    } else {
      index.overlay.removeAttribute("href");
      index.overlay.setAttribute("aria-disabled", "true");
      index.overlay.title = "select two runs or more";
    }
    index.table.hidden = !ov.runs.length;
    index.empty.hidden = !!ov.runs.length;
  }

  // ---- a run's page -------------------------------------------------------------------------------
  // The held-out certificate first: it is the claim; the in-run bound's tiles say what they are not.
  const TILES = [
    ["certificate", "the claim: held-out certificate", true],
    ["iterations", "iterations done"], ["cost_mean", "cost (batch mean)"], ["bound_cost", "in-run bound on cost"],
    ["predicted", "predicted in-run bound"], ["collision_rate", "collision rate"], ["bound_collision", "in-run bound on P(collision)"],
    ["workers", "workers (tokens)"], ["rollouts_per_s", "rollouts/s"], ["batch", "batch in flight"],
    ["eta", "ETA to the stopping rule", true],
  ];
  const CHARTS = ["cost", "collision", "throughput", "mu", "sigma"];

  function buildRun(view, id) {
    const page = el("section", { class: "run", id: `run-${id}`, "data-run": id });
    const head = el("div", { class: "runhead" });
    const stop = el("button", { type: "button", id: "stop-run", class: "stop", hidden: "",
      title: "ask the run to stop at its next iteration boundary (final policy and certificate as at any stopping rule)" }, "stop run");
    stop.addEventListener("click", () => requestStop(page.run));
    head.append(el("h2", {}, id), el("span", { class: "badge" }), el("span", { class: "what muted" }), stop,
      el("span", { id: "stop-note", class: "stop-note", hidden: "" }));
    const gone = el("p", { class: "gone-note", hidden: "" });
    const bar = el("div", { class: "toolbar" });
    const pick = el("select", { id: "compare-with" });
    const go = el("a", { id: "compare-go", class: "button", "aria-disabled": "true" }, "overlay");
    pick.addEventListener("change", () => updateCompareWith(page));
    bar.append(optionControls(() => drawRun(page.run, true)), el("span", { class: "sep" }), el("span", {}, "overlay with "), pick, go);
    const missing = el("p", { class: "missing muted", hidden: "" });
    const tiles = el("div", { class: "tiles" });
    for (const [field, label, wide] of TILES) {
      const t = el("div", { class: "tile" + (wide ? " wide" : ""), "data-field": field });
      t.append(el("div", { class: "k" }, label), el("div", { class: "v" }, "-"));
      tiles.append(t);
    }
    const grid = el("div", { class: "grid" });
    for (const name of CHARTS) grid.append(chartBox(name));
    const side = el("div", { class: "side" });
    grid.append(side);
    page.append(head, gone, bar, missing, tiles, document.getElementById("bounds-note").content.cloneNode(true), grid);
    view.append(page);
    page.run = runOf(id);
    page.run.page = page;
    page.run.side = side;
    page.run.holders = Object.fromEntries(CHARTS.map(n => [n, { box: grid.querySelector(`.chart[data-chart="${n}"]`), chart: null, key: null }]));
    return page;
  }

  function updateCompareWith(page) {
    const pick = page.querySelector("#compare-with"), go = page.querySelector("#compare-go");
    const ov = state.overview, id = page.run.id;
    if (ov) {
      const keep = pick.value;
      const others = ov.runs.filter(s => s.run !== id);
      const have = [...pick.options].map(o => o.value).join("|");
      const want = ["", ...others.map(s => s.run)].join("|");
      if (have !== want) {
        pick.replaceChildren(el("option", { value: "" }, others.length ? "a run..." : "no other run"));
        for (const s of others) pick.append(el("option", { value: s.run }, `${s.run} (${s.task || "?"} / ${s.algorithm || "?"}, ${STATE_LABEL[s.state] || s.state})`));
        pick.value = others.some(s => s.run === keep) ? keep : "";
      }
    }
    if (pick.value) {
      go.href = compareHref([id, pick.value]);
      go.setAttribute("aria-disabled", "false");
    } else {
      go.removeAttribute("href");
      go.setAttribute("aria-disabled", "true");
    }
  }

  // ---- the stop button: live runs only, after a confirmation; the server asks the run over the bus --------
  async function requestStop(run) {
    const s = run.summary;
    if (!s || s.state !== "running" || run.stopping) return;
    if (!window.confirm(`Stop run ${run.id}?\n\nIt ends at its next iteration boundary: the final policy is written and ` +
      "certified as at any stopping rule. This cannot be undone (a stopped run is finished).")) return;
    run.stopping = true;
    run.stopResult = { state: "asking", text: "asking the run to stop..." };
    renderStop(run);
    try {
      const r = await fetch(`/api/runs/${encodeURIComponent(run.id)}/stop`, {
        method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify({ reason: "stop button of the dashboard" }),
      });
      let d = {};
      try { d = await r.json(); } catch (e) { d = { error: `HTTP ${r.status}` }; }
      run.stopResult = r.ok ? { state: "requested", text: stopText(d.stop_requested) }
        : { state: r.status === 403 ? "refused" : "error", text: `stop refused: ${d.error || "HTTP " + r.status}` };
    } catch (e) {
      run.stopResult = { state: "error", text: `stop failed: the dashboard server is unreachable (${e.message})` };
    }
    run.stopping = false;
    renderStop(run);
  }

  function stopText(req) {
    return req ? `stop requested by ${req.by}${req.reason ? ` (${req.reason})` : ""}: the run ends at its next iteration boundary`
      : "stop requested: the run ends at its next iteration boundary";
  }

  function renderStop(run) {
    const page = run.page, s = run.summary, live = !!s && s.state === "running";
    const button = page.querySelector("#stop-run"), note = page.querySelector("#stop-note");
    let result = run.stopResult;
    if (live && s.stop_requested) result = { state: "requested", text: stopText(s.stop_requested) };
    else if (!live && result && result.state !== "refused" && result.state !== "error") result = null; // the run ended: its state says how
    const asked = !!(live && result && result.state === "requested");
    button.hidden = !live;
    button.disabled = !!(run.stopping || asked);
    button.textContent = asked ? "stop requested" : run.stopping ? "stopping..." : "stop run";
    note.hidden = !result;
    note.textContent = result ? result.text : "";
    note.setAttribute("data-state", result ? result.state : "");
  }

  function tile(run, field) {
    return run.page.querySelector(`.tile[data-field="${field}"] .v`);
  }
  function setTile(run, field, text, value, cls) {
    const v = tile(run, field);
    v.textContent = text;
    v.className = "v" + (cls ? " " + cls : "");
    if (value === undefined || value === null) v.removeAttribute("data-value");
    else v.setAttribute("data-value", typeof value === "string" ? value : JSON.stringify(value));
    v.title = text;
  }
  function label(run, field, text) {
    run.page.querySelector(`.tile[data-field="${field}"] .k`).textContent = text;
  }
  const cls = (v, t) => (v === null || v === undefined ? "undefined" : v >= t ? "vacuous" : "");

  function renderRun(run) {
    const page = run.page, s = run.summary;
    document.title = `${run.id}: PROPS dashboard`;
    const note = page.querySelector(".missing");
    note.hidden = !run.missing;
    note.textContent = run.missing ? `No run ${run.id} on the bus or in the run directories yet; this page shows it as soon as it appears.` : "";
    if (!s) return;
    const q = s.latest, live = s.state === "running";
    const badge = page.querySelector(".badge"), gone = page.querySelector(".gone-note");
    // A gone run's sentence (why, and how to continue it) is too long for a badge: a line of its own.
    const isGone = s.state === "away" || s.state === "stopped";
    badge.textContent = isGone ? STATE_LABEL[s.state] : s.state_text;
    badge.setAttribute("data-state", s.state);
    gone.hidden = !isGone;
    gone.textContent = isGone ? s.state_text : "";
    page.setAttribute("data-state", s.state);
    page.querySelector(".what").textContent =
      `${s.task || "?"} / ${s.algorithm || "?"}, M = ${s.M}, L = ${s.L}, delta = ${s.delta}, b = ${g4(s.b)}; from ${s.source}` +
      (s.run_dir ? ` (${s.run_dir})` : "");
    const th = s.thresholds || {};
    if (q) {
      setTile(run, "iterations", `${q.it + 1}` + (th.max_iterations ? ` / ${th.max_iterations}` : ""), q.it + 1);
      setTile(run, "cost_mean", g4(q.cost_mean), q.cost_mean);
      setTile(run, "bound_cost", boundText(q.bound_cost, s.b), q.bound_cost, cls(q.bound_cost, s.b));
      label(run, "bound_cost", "in-run bound on cost" + (th.bound_threshold != null ? ` (stop <= ${g4(th.bound_threshold)})` : ""));
      setTile(run, "predicted", q.predicted === null ? "none" : boundText(q.predicted, s.b), q.predicted, q.predicted === null ? "" : cls(q.predicted, s.b));
      setTile(run, "collision_rate", pct(q.collision_rate), q.collision_rate);
      setTile(run, "bound_collision", boundPct(q.bound_collision), q.bound_collision, cls(q.bound_collision, 1));
      label(run, "bound_collision", "in-run bound on P(collision)" + (th.collision_threshold != null ? ` (stop <= ${pct(th.collision_threshold)})` : ""));
      setTile(run, "rollouts_per_s", q.rollouts_per_s === null ? "undefined" : q.rollouts_per_s.toFixed(0), q.rollouts_per_s);
      // Workers are live only while the coordinator is: a gone run had them at its last iteration.
      if (live) setTile(run, "workers", `${q.workers} (${q.tokens})`, q.workers);
      else setTile(run, "workers", `none live (${q.workers} at iteration ${q.it})`, 0, s.state === "finished" ? "" : "gone");
    }
    if (live && s.collected !== null && s.M) {
      const frac = Math.min(1, s.collected / s.M);
      const t = tile(run, "batch");
      t.innerHTML = `<span class="bar"><span style="width:${(100 * frac).toFixed(0)}%"></span></span> ${s.collected}/${s.M}`;
      t.setAttribute("data-value", String(s.collected));
    } else setTile(run, "batch", s.state === "finished" ? "done" : live ? "-" : "none (coordinator gone)", null);
    const took = q && q.elapsed_s !== null ? `, ${duration(q.elapsed_s)} of search` : "";
    if (s.state === "finished") setTile(run, "eta", `done: ${s.state_text}${took}`, "done");
    else if (live) setTile(run, "eta", s.eta ? s.eta.text : "-", s.eta ? s.eta.by : null);
    else setTile(run, "eta", "none: the coordinator is gone (no ETA without it)", "gone", "gone");
    const c = s.certificate;
    const claimed = (v, trivial, f) => (v >= trivial ? `vacuous (>= ${f(trivial)})` : `<= ${f(v)}`);
    setTile(run, "certificate", c ? (c.targets || []).map(t => `${t.target}: cost ${claimed(t.cost_bound, t.b, g4)}, P(collision) ${claimed(t.collision_bound, 1, pct)} (K = ${t.K})`).join("; ")
      : (s.state === "finished" ? "none: no claim is made for this run" : live ? "after the stopping rule (until then: no claim)" : "none: no claim"), c ? "yes" : null);
    renderSide(run);
    renderStop(run);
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
      box.append(el("h3", {}, `The claim: held-out certificate${c.claim ? ` (claim ${c.claim})` : ""}, on samples drawn after the policy was fixed, each on its own audit coin`));
      for (const t of c.targets || []) box.append(el("div", { class: "cert", "data-target": t.target }, t.text));
      if (c.joint) box.append(el("div", { class: "cert-joint" }, c.joint));
      side.append(box);
    }
    const two = el("div", { class: "two" });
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

  function drawRun(run, force) {
    if (!run.summary || !(run.changed || force)) return;
    run.changed = false;
    for (const spec of runSpecs(run)) drawChart(run.holders[spec.name], spec);
  }

  // ---- runs overlaid ------------------------------------------------------------------------------
  const METRICS = [
    { name: "cost", title: "Cost (batch mean)", yLabel: "cost", value: q => q.cost_mean, smooth: true, trivial: "b" },
    { name: "bound_cost", title: "In-run bound on cost (eq. 5; hollow at b: vacuous)", yLabel: "cost", value: q => q.bound_cost, vacuousAt: s => s.b, trivial: "b" },
    { name: "collision", title: "Collision rate", yLabel: "probability", value: q => q.collision_rate, smooth: true, trivial: 1 },
    { name: "bound_collision", title: "In-run bound on P(collision) (eq. 5; hollow at 1: vacuous)", yLabel: "probability", value: q => q.bound_collision, vacuousAt: () => 1, trivial: 1 },
    { name: "throughput", title: "Throughput", yLabel: "rollouts/s", value: q => q.rollouts_per_s, smooth: true },
  ];
  const compare = { holders: {} };

  function buildCompare(view) {
    const page = el("section", { class: "compare" });
    const bar = el("div", { class: "toolbar" });
    const add = el("select", { id: "compare-add" });
    add.addEventListener("change", () => { if (add.value) location.href = compareHref([...route.runs, add.value]); });
    bar.append(optionControls(() => drawCompare(true)), el("span", { class: "sep" }), el("span", {}, "add "), add);
    const grid = el("div", { class: "grid" });
    for (const m of METRICS) grid.append(chartBox(m.name));
    const side = el("div", { class: "side" });
    grid.append(side);
    page.append(el("div", { class: "runhead" }, ""), bar, document.getElementById("bounds-note").content.cloneNode(true), grid);
    page.firstChild.append(el("h2", {}, route.runs.length >= 2 ? `${route.runs.length} runs overlaid` : "Overlay: name two runs or more"));
    view.append(page);
    compare.page = page;
    compare.side = side;
    compare.add = add;
    for (const m of METRICS) compare.holders[m.name] = { box: grid.querySelector(`.chart[data-chart="${m.name}"]`), chart: null, key: null };
    if (route.runs.length < 2) {
      page.firstChild.append(el("p", { class: "muted" }, "Select runs on the index and press \"overlay selected\", or give /compare?runs=A,B."));
    }
  }

  const colorOf = id => COLORS[Math.max(0, route.runs.indexOf(id)) % COLORS.length];

  function compareSpecs() {
    const runs = route.runs.map(id => state.runs[id]).filter(r => r && r.summary);
    const top = Math.max(-1, ...runs.map(r => (r.rows.length ? r.rows[r.rows.length - 1].it : -1)));
    const x = Array.from({ length: top + 1 }, (_, i) => i);
    const b = Math.max(0, ...runs.map(r => r.summary.b || 0));
    const k = opts.smooth;
    return METRICS.map(m => {
      const trivial = m.trivial === "b" ? b : m.trivial;
      const spec = { name: m.name, title: m.title + (m.smooth && k > 1 ? `, mean of last ${k}` : ""), yLabel: m.yLabel, x,
        y: trivial ? { lo: 0, hi: 1.05 * trivial, top: trivial } : { lo: 0 }, series: [] };
      for (const r of runs) {
        const values = new Array(x.length).fill(null), marks = [];
        for (const q of r.rows) {
          const v = m.value(q);
          const at = m.vacuousAt ? m.vacuousAt(r.summary) : null;
          if (at !== null && v !== null && v >= at) marks.push([q.it, at]); // drawn hollow, not as a value of the line
          else values[q.it] = v;
        }
        const s = series(r.id, r.id, line(colorOf(r.id)), m.smooth ? smooth(values, k) : values);
        s.marks = marks;
        s.emptyText = `${r.id}: ${r.rows.length ? "none defined" : "no iteration yet"}`;
        spec.series.push(s);
      }
      return spec;
    });
  }

  function drawCompare(force) {
    const runs = route.runs.map(id => state.runs[id]).filter(Boolean);
    if (!force && !runs.some(r => r.changed)) return;
    for (const r of runs) r.changed = false;
    if (!runs.some(r => r.summary)) return;
    for (const spec of compareSpecs()) drawChart(compare.holders[spec.name], spec);
  }

  function renderCompareSide() {
    const side = compare.side;
    side.replaceChildren(el("h3", {}, "Runs"));
    const t = el("table", { class: "runs-legend" });
    for (const id of route.runs) {
      const r = state.runs[id], s = r && r.summary;
      const tr = el("tr", { "data-run": id });
      const sw = el("td");
      sw.append(el("span", { class: "swatch", style: `background:${colorOf(id)}` }));
      const name = el("td");
      name.append(el("a", { href: runHref(id) }, id));
      const what = el("td", { class: "muted" });
      if (s) {
        const best = (s.best || {}).bound_cost;
        what.textContent = `${s.task || "?"} / ${s.algorithm || "?"}, ${STATE_LABEL[s.state] || s.state}, ${s.iterations} it, ` +
          `best in-run bound ${bestText(best, s.b, g4)[0]}, held-out certificate ${s.certificate ? "yes" : "no"}`;
      } else what.textContent = r && r.missing ? "not on the bus or in the run directories (yet)" : "...";
      const drop = el("td");
      const rest = route.runs.filter(x => x !== id);
      drop.append(el("a", { href: compareHref(rest), class: "drop", title: "take this run off the overlay" }, "remove"));
      tr.append(sw, name, what, drop);
      t.append(tr);
    }
    side.append(t);
    const ov = state.overview;
    if (ov) {
      const others = ov.runs.filter(s => !route.runs.includes(s.run));
      const have = [...compare.add.options].map(o => o.value).join("|");
      if (have !== ["", ...others.map(s => s.run)].join("|")) {
        compare.add.replaceChildren(el("option", { value: "" }, others.length ? "a run..." : "no other run"));
        for (const s of others) compare.add.append(el("option", { value: s.run }, `${s.run} (${s.task || "?"} / ${s.algorithm || "?"})`));
      }
    }
  }

  // ---- polling ------------------------------------------------------------------------------------
  function runOf(id) {
    return state.runs[id] ||= { id, rows: [], epoch: -1, version: -1, summary: null, missing: false, changed: true, plotted: null };
  }

  async function getJSON(url) {
    const r = await fetch(url, { cache: "no-store" });
    if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
    return r.json();
  }

  async function fetchRun(id) {
    const run = runOf(id);
    const since = run.rows.length ? run.rows[run.rows.length - 1].it + 1 : 0;
    const r = await fetch(`/api/runs/${encodeURIComponent(id)}?since=${since}&epoch=${run.epoch}`, { cache: "no-store" });
    if (r.status === 404) { run.missing = true; return run; }
    if (!r.ok) throw new Error(`/api/runs/${id}: HTTP ${r.status}`);
    const d = await r.json();
    run.missing = false;
    run.changed = run.changed || d.full || d.rows.length > 0 || d.summary.version !== run.version || (run.summary && run.summary.state !== d.summary.state);
    run.rows = d.full ? d.rows : run.rows.concat(d.rows);
    run.summary = d.summary;
    run.epoch = d.summary.epoch;
    run.version = d.summary.version;
    renderBus(d.bus);
    return run;
  }

  function renderBus(b) {
    if (!b) return;
    const bus = document.getElementById("bus");
    bus.textContent = "bus: " + b.text;
    bus.setAttribute("data-state", b.state);
  }

  function renderTop(ov) {
    renderBus(ov.bus);
    document.getElementById("runs-dir").textContent = ov.runs_dir ? `run directories: ${ov.runs_dir}` : "";
    document.getElementById("unreadable").textContent = ov.unreadable ? `${ov.unreadable} unreadable records (last: ${ov.last_unreadable})` : "";
  }

  function crumbs() {
    const nav = document.getElementById("crumbs");
    if (route.view === "index") { nav.append(el("span", {}, "runs")); return; }
    nav.append(el("a", { href: "/" + optQuery() }, "runs"), " / ");
    nav.append(el("span", {}, route.view === "run" ? route.run : `overlay of ${route.runs.join(", ")}`));
  }

  async function poll() {
    try {
      const listNow = route.view === "index" || state.polls % LIST_EVERY === 0;
      if (listNow) {
        state.overview = await getJSON("/api/runs");
        renderTop(state.overview);
      }
      if (route.view === "index") renderIndex();
      else if (route.view === "run") {
        const run = await fetchRun(route.run);
        const page = run.page;
        renderRun(run);
        drawRun(run);
        updateCompareWith(page);
      } else {
        for (const id of route.runs) await fetchRun(id);
        drawCompare();
        renderCompareSide();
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

  function start() {
    const view = document.getElementById("view");
    view.replaceChildren();
    view.setAttribute("data-view", route.view);
    crumbs();
    if (route.view === "index") buildIndex(view);
    else if (route.view === "run") buildRun(view, route.run);
    else buildCompare(view);
    let pending = null;
    window.addEventListener("resize", () => {
      clearTimeout(pending);
      pending = setTimeout(() => {
        if (route.view === "run") drawRun(state.runs[route.run], true);
        else if (route.view === "compare") drawCompare(true);
      }, 50);
    });
    poll();
  }

  start();
})();
