// quatd view: strip charts and numbers from the server's /ws pushes.  Plain JavaScript and
// canvas: nothing is fetched from the network (a lab PC may have none).
"use strict";
const WINDOW = 10.0;                       // seconds shown
const COLORS = ["#d62728", "#2ca02c", "#1f77b4", "#9467bd", "#8c564b", "#e377c2"];
const AXES = ["x", "y", "z"];
const ANGLES = ["roll", "pitch", "yaw"];
const state = { traces: {}, flags: { seq: [], values: [] }, about: null, charts: {} };

function fmt(v, d = 6) { return v === null || v === undefined ? "NaN" : v.toFixed(d); }

function keep(name, tr, rate) {
  // append the new rows, drop those older than the window
  const t = state.traces[name] || (state.traces[name] = { seq: [], values: [] });
  t.seq.push(...tr.seq); t.values.push(...tr.values);
  const last = t.seq.length ? t.seq[t.seq.length - 1] : 0;
  let cut = 0;
  while (cut < t.seq.length && t.seq[cut] < last - WINDOW * rate) cut++;
  if (cut) { t.seq.splice(0, cut); t.values.splice(0, cut); }
}

function chart(id, title, width) {
  if (state.charts[id]) return state.charts[id];
  const div = document.createElement("div");
  div.innerHTML = `<div>${title}</div>`;
  const c = document.createElement("canvas");
  c.width = Math.min(1100, window.innerWidth - 60); c.height = 90; c.id = "chart-" + id;
  div.appendChild(c);
  document.getElementById("charts").appendChild(div);
  return (state.charts[id] = { canvas: c, width });
}

function draw(id, title, name, columns, rate) {
  const t = state.traces[name];
  if (!t || !t.seq.length) return;
  const ch = chart(id, title, columns.length);
  const g = ch.canvas.getContext("2d"), W = ch.canvas.width, H = ch.canvas.height - 8;
  g.clearRect(0, 0, W, ch.canvas.height);
  const last = t.seq[t.seq.length - 1], first = last - WINDOW * rate;
  let lo = Infinity, hi = -Infinity;
  for (const row of t.values) for (const c of columns) {
    const v = row[c]; if (v !== null) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  }
  if (!isFinite(lo)) return;
  if (hi - lo < 1e-9) { hi += 0.5; lo -= 0.5; }
  const x = s => (s - first) / (last - first || 1) * W;
  const y = v => H - (v - lo) / (hi - lo) * (H - 4) - 2;
  columns.forEach((c, j) => {
    g.strokeStyle = COLORS[j % COLORS.length]; g.beginPath();
    let pen = false;
    t.seq.forEach((s, i) => {
      const v = t.values[i][c];
      if (v === null) { pen = false; return; }
      if (pen) g.lineTo(x(s), y(v)); else { g.moveTo(x(s), y(v)); pen = true; }
    });
    g.stroke();
  });
  g.fillStyle = "#666"; g.fillText(`${hi.toPrecision(4)}`, 2, 10);
  g.fillText(`${lo.toPrecision(4)}`, 2, H - 2);
  const f = state.flags;  // the status band: red where a sample was flagged
  g.fillStyle = "#d62728";
  f.seq.forEach((s, i) => { if (f.values[i] && s >= first) g.fillRect(x(s), H + 2, 2, 6); });
}

function bits(word) {
  const names = ["STALE", "INTERPOLATED", "EXTRAPOLATED", "GAP_BEFORE", "INVALID_INPUT",
                 "PASSTHROUGH", "HELD", "MISSING_SENSOR", "SENSOR_INCONSISTENT"];
  const on = names.filter((_, b) => word & (1 << b));
  return on.length ? on.join("|") : "OK";
}

function show(doc) {
  const a = doc.about, rate = a.rate_hz;
  if (!state.about) {
    state.about = a;
    document.getElementById("table").textContent = a.table;
    document.getElementById("about").textContent =
      `${a.sensors} sensors at ${a.rate_hz} Hz, order ${a.order}, units ${a.units}, ` +
      `angles ${a.angle_units}, gravity removed ${a.gravity}, mounts ` +
      `${a.mount.length ? JSON.stringify(a.mount) : "none"}; reading ` +
      a.sinks.map(s => `${s.address} (${s.publish})`).join(", ");
    document.getElementById("decimation").textContent = a.decimation;
  }
  for (const [name, tr] of Object.entries(doc.traces)) keep(name, tr, rate);
  const f = state.flags;
  f.seq.push(...doc.flags.seq); f.values.push(...doc.flags.values);
  while (f.seq.length && f.seq[0] < f.seq[f.seq.length - 1] - WINDOW * rate) {
    f.seq.shift(); f.values.shift();
  }
  const L = doc.latest;
  document.getElementById("latest-seq").textContent = L.seq ?? "–";
  const st = document.getElementById("latest-status");
  st.textContent = L.status === undefined ? "–" : `${L.status} (${bits(L.status)})`;
  st.className = L.status ? "bad" : "ok";
  let rows = "<tr><th></th>" + AXES.map(x => `<th>world ${x}</th>`).join("") +
             AXES.map(x => `<th>body ${x}</th>`).join("") + "</tr>" +
             `<tr><th>seq</th><td colspan=3>${L.seq ?? "–"}</td>` +
             `<td colspan=3 id="latest-body-seq">${L.body_seq ?? "–"}</td></tr>`;
  for (let k = 0; k < a.sensors; k++) {
    rows += `<tr><th>sensor ${k}</th>` + AXES.map((x, j) =>
      `<td id="latest-world-${k}-${x}">${L.world ? fmt(L.world[3 * k + j]) : "–"}</td>`).join("") +
      AXES.map((x, j) =>
      `<td id="latest-body-${k}-${x}">${L.body ? fmt(L.body[3 * k + j]) : "–"}</td>`).join("") +
      "</tr>";
  }
  if (L.angles) rows += "<tr><th>attitude</th>" + ANGLES.map((n, j) =>
    `<td id="latest-${n}">${fmt(L.angles[j])}</td>`).join("") + "<td colspan=3>rad</td></tr>";
  for (const name of Object.keys(L)) {
    if (["seq", "t", "world", "body", "body_seq", "angles", "status"].includes(name)) continue;
    rows += `<tr><th>${name}</th>` + L[name].map((v, j) =>
      `<td id="latest-${name}-${j}">${fmt(v)}</td>`).join("") + "</tr>";
  }
  document.getElementById("latest").innerHTML = rows;
  document.getElementById("counts").innerHTML = Object.entries(doc.status_counts)
    .map(([n, c]) => `<tr><th>${n}</th><td id="count-${n}" class="${c ? "bad" : ""}">${c}</td></tr>`)
    .join("");
  document.getElementById("flags-now").textContent = L.status === undefined ? "–" : bits(L.status);
  const c = doc.control, lat = c.latency_us || {}, cnt = c.counters || {};
  document.getElementById("control-error").textContent = doc.control_error || "";
  document.getElementById("control").innerHTML =
    ["p50", "p99", "p999", "max"].map(p =>
      `<tr><th>latency ${p}</th><td id="latency-${p}">${lat[p] === undefined ? "–" : lat[p].toFixed(0)} µs</td></tr>`).join("") +
    ["samples_out", "gaps", "stale", "invalid", "dropped", "sink_errors"].map(k =>
      `<tr><th>${k}</th><td id="counter-${k}">${cnt[k] ?? "–"}</td></tr>`).join("");
  // the latency histogram (log-spaced bins, as the daemon keeps them), p50 and p99 marked
  const lg = document.getElementById("latency").getContext("2d");
  const bins = c.latency_bins_us || [];
  lg.clearRect(0, 0, 260, 90);
  if (bins.length) {
    const lo = Math.log10(bins[0][0]), hi = Math.log10(bins[bins.length - 1][0]) + 0.05;
    const top = Math.max(...bins.map(b => b[1]));
    const bx = v => 4 + (Math.log10(v) - lo) / (hi - lo || 1) * 250;
    lg.fillStyle = "#1f77b4";
    for (const [edge, count] of bins) {
      const h = Math.max(1, count / top * 70);
      lg.fillRect(bx(edge) - 2, 76 - h, 3, h);
    }
    lg.fillStyle = "#222"; lg.font = "10px sans-serif";
    lg.fillText(`${bins[0][0].toFixed(0)} µs`, 2, 88);
    lg.fillText(`${bins[bins.length - 1][0].toFixed(0)} µs`, 200, 88);
    for (const [p, col] of [["p50", "#2ca02c"], ["p99", "#d62728"]]) {
      if (lat[p] === undefined) continue;
      lg.fillStyle = col; lg.fillRect(bx(lat[p]), 4, 1, 72); lg.fillText(p, bx(lat[p]) + 2, 12);
    }
  }
  for (let k = 0; k < a.sensors; k++) {
    draw(`world-${k}`, `sensor ${k}: world frame (${a.units})`, "world", [3 * k, 3 * k + 1, 3 * k + 2], rate);
    draw(`body-${k}`, `sensor ${k}: body frame (${a.units})`, "body", [3 * k, 3 * k + 1, 3 * k + 2], rate);
  }
  draw("angles", "attitude: roll, pitch, yaw (rad)", "angles", [0, 1, 2], rate);
  for (const name of Object.keys(state.traces)) {
    if (["world", "body", "angles"].includes(name)) continue;
    const width = state.traces[name].values[0]?.length || 0;
    draw(name, name, name, [...Array(Math.min(width, 6)).keys()], rate);
  }
  document.getElementById("samples").textContent = doc.samples;
  document.getElementById("blocks").textContent = doc.blocks;
  document.getElementById("missed").textContent = doc.missed;
  document.getElementById("skipped").textContent = doc.server.skipped;
  document.body.dataset.updates = String(Number(document.body.dataset.updates || 0) + 1);
}

function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  ws.onmessage = e => show(JSON.parse(e.data));
  ws.onclose = () => setTimeout(connect, 1000);
}
connect();
