// quatd view: strip charts and numbers from the server's /ws pushes.  Plain JavaScript and
// canvas: nothing is fetched from the network (a lab PC may have none).
//
// Each push carries, per kind of row (world, body, angles, a stage's channel), the rows the
// page does not have yet, that kind's epoch (it moves when the daemon starts a new run or
// the samples' time goes back: the page then drops what it holds) and now_t, "now" on the
// samples' own clock (the latest sample's time plus how long ago it was read).  A chart's
// right edge is now; its time axis is seconds before now, so a stream that stops slides
// away from the edge.
"use strict";
const WINDOW = 10.0;                       // seconds shown
const COLORS = ["#d62728", "#2ca02c", "#1f77b4", "#9467bd", "#8c564b", "#e377c2",
                "#ff7f0e", "#17becf", "#bcbd22", "#393b79"];
const AXES = ["x", "y", "z"];
const ANGLES = ["roll", "pitch", "yaw"];
const PAD = { left: 54, right: 14, top: 6, band: 7 };   // CSS px around the plot
const FRAME_MS = 40;                       // the charts are drawn 25 times a second at most
const NUMBERS_MS = 100;                    // the numbers 10 times a second
const state = { traces: {}, flags: null, about: null, charts: {}, updates: 0, draws: 0,
               drawing: false, nextDraw: 0, numbering: false, numbersAt: 0, shown: 0 };

function setHTML(id, html) {   // the DOM is touched only when the text changes
  const el = document.getElementById(id);
  if (el.dataset.html !== html) { el.innerHTML = html; el.dataset.html = html; }
}

function fmt(v, d = 6) { return v === null || v === undefined ? "NaN" : v.toFixed(d); }

function keep(old, tr, nowT) {
  // a new epoch replaces what the page holds; rows older than the window are dropped
  let t = old;
  if (!t || t.epoch !== tr.epoch) t = { epoch: tr.epoch, seq: [], t: [], values: [] };
  t.seq.push(...tr.seq); t.t.push(...tr.t); t.values.push(...tr.values);
  t.nowT = nowT; t.age = tr.age_s;
  if (nowT !== null) {
    let cut = 0;
    while (cut < t.t.length - 1 && t.t[cut + 1] < nowT - WINDOW) cut++;  // one beyond the edge
    if (cut) { t.seq.splice(0, cut); t.t.splice(0, cut); t.values.splice(0, cut); }
  }
  return t;
}

function niceStep(span) {
  const p = Math.pow(10, Math.floor(Math.log10(span)));
  for (const m of [1, 2, 2.5, 5, 10]) if (m * p >= span) return m * p;
  return 10 * p;
}

function chart(id, title, legend) {
  // one chart: title and legend, the canvas, the time axis's labels under it
  if (state.charts[id]) return state.charts[id];
  const div = document.createElement("div");
  div.className = "chart"; div.id = "chart-" + id;
  const t = document.createElement("div");
  t.className = "title";
  t.innerHTML = `${title}<span class="legend">` + legend.map((l, j) =>
    `<span style="color:${COLORS[j % COLORS.length]}">${l}</span>`).join("") + "</span>";
  const c = document.createElement("canvas");
  const axis = document.createElement("div");
  axis.className = "axis";
  div.append(t, c, axis);
  document.getElementById("charts").appendChild(div);
  return (state.charts[id] = { div, canvas: c, axis, width: 0 });
}

function missing(id, title, why) {
  if (state.charts[id]) return;
  const div = document.createElement("div");
  div.className = "chart missing"; div.id = "chart-" + id;
  div.innerHTML = `<div class="title">${title}</div><div class="why">not charted: ${why}</div>`;
  document.getElementById("charts").appendChild(div);
  state.charts[id] = { div };
}

function layout(ch) {
  // size the canvas to its box (device pixels) and place the time axis's labels
  const dpr = window.devicePixelRatio || 1;
  const W = ch.canvas.clientWidth, H = ch.canvas.clientHeight;
  if (W === ch.width && ch.canvas.height === Math.round(H * dpr)) return;
  ch.width = W;
  ch.canvas.width = Math.round(W * dpr); ch.canvas.height = Math.round(H * dpr);
  const x0 = PAD.left, x1 = W - PAD.right;
  const every = (x1 - x0) / WINDOW >= 44 ? 1 : 2;   // a label a second while they fit
  let html = "";
  for (let s = WINDOW; s >= 0; s -= every) {
    const x = x0 + (WINDOW - s) / WINDOW * (x1 - x0);
    html += `<span class="tick" data-s="${s}" style="left:${x.toFixed(1)}px">` +
            `${s === 0 ? "now" : "-" + s + " s"}</span>`;
  }
  ch.axis.innerHTML = html;
}

function draw(id, title, legend, tr, columns, gapS) {
  const ch = chart(id, title, legend);
  layout(ch);
  const dpr = window.devicePixelRatio || 1;
  const g = ch.canvas.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  const W = ch.width, H = ch.canvas.height / dpr;
  const x0 = PAD.left, x1 = W - PAD.right, y0 = PAD.top, y1 = H - PAD.band - 4;
  // the geometry, in device pixels, for whoever reads the canvas (the browser test)
  ch.canvas.dataset.plot = [x0, y0, x1, y1].map(v => Math.round(v * dpr)).join(",");
  ch.canvas.dataset.band = [y1 + 3, y1 + 3 + PAD.band].map(v => Math.round(v * dpr)).join(",");
  g.clearRect(0, 0, W, H);
  const nowT = tr ? tr.nowT : null;
  // the time grid: a line a second, now at the right edge
  g.strokeStyle = "#e4e4e4"; g.lineWidth = 1;
  g.beginPath();
  for (let s = 0; s <= WINDOW; s++) {
    const x = Math.round(x0 + (WINDOW - s) / WINDOW * (x1 - x0)) + 0.5;
    g.moveTo(x, y0); g.lineTo(x, y1);
  }
  g.stroke();
  g.strokeStyle = "#999"; g.strokeRect(x0 + 0.5, y0 + 0.5, x1 - x0 - 1, y1 - y0);
  if (!tr || nowT === null || !tr.t.length) {
    g.fillStyle = "#888"; g.font = "12px sans-serif"; g.fillText("no data yet", x0 + 8, y0 + 16);
    return;
  }
  ch.canvas.dataset.now = String(nowT);
  const first = nowT - WINDOW;
  let lo = Infinity, hi = -Infinity;
  const T = tr.t, V = tr.values;
  for (let i = 0; i < T.length; i++) {
    if (T[i] < first) continue;
    const row = V[i];
    for (const c of columns) {
      const v = row[c];
      if (v !== null) { if (v < lo) lo = v; if (v > hi) hi = v; }
    }
  }
  if (!isFinite(lo)) { lo = -1; hi = 1; }
  if (hi - lo < 1e-9) { hi += 0.5; lo -= 0.5; }
  const step = niceStep((hi - lo) / 4);
  lo = Math.floor(lo / step) * step; hi = Math.ceil(hi / step) * step;
  const y = v => y1 - (v - lo) / (hi - lo) * (y1 - y0 - 4) - 2;
  // the value grid and its labels
  g.font = "10px sans-serif"; g.textAlign = "right"; g.textBaseline = "middle";
  const mant = step / Math.pow(10, Math.floor(Math.log10(step)));
  const digits = Math.min(6, Math.max(0, Math.ceil(-Math.log10(step))) + (Math.abs(mant - 2.5) < 1e-6 ? 1 : 0));
  for (let v = lo; v <= hi + step / 2; v += step) {
    const yy = Math.round(y(v)) + 0.5;
    g.strokeStyle = Math.abs(v) < step / 2 ? "#bbb" : "#ececec";
    g.beginPath(); g.moveTo(x0, yy); g.lineTo(x1, yy); g.stroke();
    g.fillStyle = "#555"; g.fillText((Math.abs(v) < step / 2 ? 0 : v).toFixed(digits), x0 - 4, yy);
  }
  g.textAlign = "left"; g.textBaseline = "alphabetic";
  // the traces, clipped to the plot; the pen lifts over a NaN or a gap in time
  g.save();
  g.beginPath(); g.rect(x0, y0, x1 - x0, y1 - y0); g.clip();
  g.lineWidth = 1;
  const kx = (x1 - x0) / WINDOW, ky = (y1 - y0 - 4) / (hi - lo);
  columns.forEach((c, j) => {
    g.strokeStyle = COLORS[j % COLORS.length]; g.beginPath();
    let pen = false, prev = -Infinity;
    for (let i = 0; i < T.length; i++) {
      const s = T[i], v = V[i][c];
      if (v === null || s - prev > gapS) pen = false;
      prev = s;
      if (v === null) continue;
      const px = x0 + (s - first) * kx, py = y1 - 2 - (v - lo) * ky;
      if (pen) g.lineTo(px, py); else { g.moveTo(px, py); pen = true; }
    }
    g.stroke();
  });
  g.restore();
  if (tr.age > 1.0) {
    g.fillStyle = "#666"; g.font = "12px sans-serif";
    g.fillText(`no data for ${tr.age.toFixed(0)} s`, x1 - 110, y0 + 16);
  }
  // the status band: red where the samples since the previous row were flagged
  g.fillStyle = "#eee"; g.fillRect(x0, y1 + 3, x1 - x0, PAD.band);
  g.fillStyle = "#d62728";
  for (const [a, b] of flaggedRuns()) {
    const xa = Math.max(x0, x0 + (a - first) * kx), xb = Math.min(x1, x0 + (b - first) * kx);
    if (xb > x0 && xa < x1) g.fillRect(xa, y1 + 3, Math.max(1, xb - xa), PAD.band);
  }
}

function flaggedRuns() {
  // the flagged stretches [from, to] (s) of the status band, made once per frame
  const f = state.flags;
  if (state.runsAt === state.updates) return state.runs;
  const runs = [];
  if (f) for (let i = 1; i < f.t.length; i++) {
    if (!f.values[i]) continue;
    const last = runs[runs.length - 1];
    if (last && last[1] === f.t[i - 1]) last[1] = f.t[i]; else runs.push([f.t[i - 1], f.t[i]]);
  }
  state.runs = runs; state.runsAt = state.updates;
  return runs;
}

function bits(word) {
  // the names of the bits set in a status word, as the daemon names them (about.status_bits)
  const on = Object.entries(state.about.status_bits).filter(([, b]) => word & b).map(([n]) => n);
  return on.length ? on.join("|") : "OK";
}

function groups(name, info) {
  // a channel's charts: [title suffix, legend, columns]
  const labels = info.labels;
  if (labels.some(l => l.includes("."))) {          // (K, 3): one chart per first index
    const by = {};
    labels.forEach((l, j) => { const [k, a] = l.split("."); (by[k] = by[k] || [[], []]); by[k][0].push(a); by[k][1].push(j); });
    return Object.entries(by).map(([k, [leg, cols]]) => [`${name} ${k}`, leg, cols]);
  }
  if (name === "dof" && labels.length === 6) {
    const u = state.about.units;
    return [["dof: translation (" + u + ")", labels.slice(0, 3), [0, 1, 2]],
            ["dof: rotation (rad/s²)", labels.slice(3), [3, 4, 5]]];
  }
  return [[`${name} (${info.doc})`, labels, labels.map((_, j) => j)]];
}

function charts() {
  const a = state.about, T = state.traces, gap = 3.0 / a.points_per_s;
  for (let k = 0; k < a.sensors; k++) {
    const cols = [3 * k, 3 * k + 1, 3 * k + 2];
    draw(`world-${k}`, `sensor ${k}: world frame (${a.units})`, AXES, T.world, cols, gap);
    if (T.body || a.sinks.some(s => s.publish === "body"))
      draw(`body-${k}`, `sensor ${k}: body frame (${a.units})`, AXES, T.body, cols, gap);
  }
  if (a.sinks.some(s => s.angles) || T.angles)
    draw("angles", "attitude: roll, pitch, yaw (rad)", ANGLES, T.angles, [0, 1, 2], gap);
  for (const [name, info] of Object.entries(a.channels)) {
    if (!info.dtype.startsWith("float")) continue;   // a bitmask is no trace
    for (const [title, leg, cols] of groups(name, info))
      draw(`${name}-${cols[0]}`, title, leg, T[name], cols, gap);
  }
  for (const m of a.unpublished) missing(m.name, m.title, m.why);
}

function histogram(bins, lat) {
  const cv = document.getElementById("latency"), lg = cv.getContext("2d");
  const W = cv.width, span = W - 10;
  lg.clearRect(0, 0, W, cv.height);
  if (!bins.length) return;
  const lo = Math.log10(bins[0][0]), hi = Math.log10(bins[bins.length - 1][0]) + 0.05;
  const top = Math.max(...bins.map(b => b[1]));
  const bx = v => 4 + (Math.log10(v) - lo) / (hi - lo || 1) * span;
  lg.fillStyle = "#1f77b4";
  for (const [edge, count] of bins) {
    const h = Math.max(1, count / top * 70);
    lg.fillRect(bx(edge) - 2, 76 - h, 3, h);
  }
  lg.fillStyle = "#222"; lg.font = "10px sans-serif";
  lg.fillText(`${bins[0][0].toFixed(0)} µs`, 2, 88);
  lg.textAlign = "right";
  lg.fillText(`${bins[bins.length - 1][0].toFixed(0)} µs`, W - 2, 88);
  lg.textAlign = "left";
  for (const [p, col] of [["p50", "#2ca02c"], ["p99", "#d62728"]]) {
    if (lat[p] === undefined) continue;
    lg.fillStyle = col; lg.fillRect(bx(lat[p]), 4, 1, 72); lg.fillText(p, bx(lat[p]) + 2, 12);
  }
}

function numbers(doc) {
  // the latest sample, the status counts, the daemon's status, the stream's state
  const a = state.about, L = doc.latest;
  const S = doc.streams, when = S.last_restart ? new Date(S.last_restart * 1000).toLocaleTimeString() : "";
  const age = doc.traces.world ? doc.traces.world.age_s : null;
  document.getElementById("state").textContent =
    (age === null ? "no data from the daemon yet" : age > 1 ? `no data for ${age.toFixed(0)} s` : "live") +
    (S.restarts || S.counter_back ? `; the stream started over ${S.restarts + S.counter_back} time(s), ` +
      `latest at ${when} (the charts started again)` : "") +
    (S.late ? `; ${S.late} late datagrams skipped` : "");
  document.getElementById("latest-seq").textContent = L.seq ?? "–";
  const st = document.getElementById("latest-status");
  st.textContent = L.status === undefined ? "–" : `${L.status} (${bits(L.status)})`;
  st.className = L.status ? "bad" : "ok";
  const body = L.body !== undefined;
  let rows = "<tr><th></th>" + AXES.map(x => `<th>world ${x}</th>`).join("") +
             (body ? AXES.map(x => `<th>body ${x}</th>`).join("") : "") + "</tr>" +
             `<tr><th>seq</th><td colspan=3>${L.seq ?? "–"}</td>` +
             (body ? `<td colspan=3 id="latest-body-seq">${L.body_seq ?? "–"}</td>` : "") + "</tr>";
  for (let k = 0; k < a.sensors; k++) {
    rows += `<tr><th>sensor ${k}</th>` + AXES.map((x, j) =>
      `<td id="latest-world-${k}-${x}">${L.world ? fmt(L.world[3 * k + j]) : "–"}</td>`).join("") +
      (body ? AXES.map((x, j) =>
      `<td id="latest-body-${k}-${x}">${fmt(L.body[3 * k + j])}</td>`).join("") : "") + "</tr>";
  }
  if (L.angles) rows += "<tr><th>attitude</th>" + ANGLES.map((n, j) =>
    `<td id="latest-${n}">${fmt(L.angles[j])}</td>`).join("") + "<td>rad</td></tr>";
  for (const name of Object.keys(L)) {
    if (["seq", "t", "world", "body", "body_seq", "angles", "status"].includes(name)) continue;
    for (let j = 0; j < L[name].length; j += 3)
      rows += `<tr><th>${j ? "" : name}</th>` + L[name].slice(j, j + 3).map((v, i) =>
        `<td id="latest-${name}-${j + i}">${fmt(v)}</td>`).join("") + "</tr>";
  }
  setHTML("latest", rows);
  setHTML("counts", Object.entries(doc.status_counts)
    .map(([n, c]) => `<tr><th>${n}</th><td id="count-${n}" class="${c ? "bad" : ""}">${c}</td></tr>`)
    .join(""));
  document.getElementById("flags-now").textContent = L.status === undefined ? "–" : bits(L.status);
  const c = doc.control, lat = c.latency_us || {}, cnt = c.counters || {};
  document.getElementById("control-error").textContent = doc.control_error || "";
  setHTML("control",
    `<tr><th>pid, up</th><td id="daemon-pid">${c.pid ?? "–"}, ${c.uptime_s === undefined ? "–" : c.uptime_s.toFixed(0) + " s"}</td></tr>` +
    ["p50", "p99", "p999", "max"].map(p =>
      `<tr><th>latency ${p}</th><td id="latency-${p}">${lat[p] === undefined ? "–" : lat[p].toFixed(0)} µs</td></tr>`).join("") +
    ["samples_out", "gaps", "stale", "invalid", "dropped", "sink_errors"].map(k =>
      `<tr><th>${k}</th><td id="counter-${k}">${cnt[k] ?? "–"}</td></tr>`).join(""));
  // the latency histogram (log-spaced bins, as the daemon keeps them), p50 and p99 marked;
  // drawn when the daemon's status was read again (once a second)
  const bins = c.latency_bins_us || [];
  if (c.uptime_s !== state.histogramAt) {
    state.histogramAt = c.uptime_s;
    histogram(bins, lat);
  }
  document.getElementById("samples").textContent = doc.samples;
  document.getElementById("blocks").textContent = doc.blocks;
  document.getElementById("missed").textContent = doc.missed;
  document.getElementById("skipped").textContent = doc.server.skipped;
  state.shown = state.updates;
  document.body.dataset.shown = String(state.shown);
}

function show(doc) {
  const began = performance.now();
  const a = doc.about;
  if (!state.about) {
    state.about = a;
    document.getElementById("table").textContent = a.table;
    document.getElementById("about").textContent =
      `${a.sensors} sensors at ${a.rate_hz} Hz, order ${a.order}, units ${a.units}, ` +
      `angles ${a.angle_units}, gravity removed ${a.gravity}, mounts ` +
      `${a.mount.length ? JSON.stringify(a.mount) : "none"}; reading ` +
      a.sinks.map(s => `${s.address} (${s.publish})`).join(", ");
    document.getElementById("decimation").textContent = a.decimation;
    document.getElementById("slot").textContent = (1000 / a.points_per_s).toFixed(0);
  }
  for (const [name, tr] of Object.entries(doc.traces))
    state.traces[name] = keep(state.traces[name], tr, tr.now_t);
  state.flags = keep(state.flags, doc.flags, doc.flags.now_t);
  if (!state.drawing) {
    // the charts are drawn in a frame of their own, at most one every FRAME_MS and with as
    // long again idle as the last one took: on a slow or busy host the pushes (the data)
    // keep coming at their rate, the charts move in fewer, larger steps
    state.drawing = true;
    const wait = Math.max(0, state.nextDraw - performance.now());
    setTimeout(() => requestAnimationFrame(() => {
      const began = performance.now();
      state.drawing = false; charts(); state.draws++;
      const end = performance.now();
      state.drawMs = end - began;
      state.nextDraw = Math.max(began + FRAME_MS, end + state.drawMs);
      document.body.dataset.draws = String(state.draws);
    }), wait);
  }
  state.doc = doc;
  if (!state.numbering) {
    // the numbers at most every NUMBERS_MS (the latest push's): text a reader can follow,
    // and a page relaid out 10 times a second, not 30
    state.numbering = true;
    setTimeout(() => { state.numbering = false; state.numbersAt = performance.now();
                       numbers(state.doc); },
               Math.max(0, state.numbersAt + NUMBERS_MS - performance.now()));
  }
  state.updates++;
  state.showMs = performance.now() - began;  // what a push costs the page, drawing aside
  document.body.dataset.updates = String(state.updates);
}

window.addEventListener("resize", () => { if (state.about) charts(); });

function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  // each push taken asks for the next: the server never sends faster than the page takes
  ws.onmessage = e => { show(JSON.parse(e.data)); ws.send("next"); };
  ws.onclose = () => {
    document.getElementById("state").textContent = "not connected to the view server: retrying";
    setTimeout(connect, 1000);
  };
}
connect();
