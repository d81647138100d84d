// Live plot of the host's telemetry stream (Server-Sent Events), plain canvas.
"use strict";

const WINDOW_S = 10;          // seconds of history on screen
const MAX_POINTS = 5000;      // per series, bounded memory
const params = new URLSearchParams(location.search);
const wanted = params.get("target");
// ?events=N: close the stream after N events (a still picture, e.g. for a screenshot).
const maxEvents = params.has("events") ? Number(params.get("events")) : Infinity;
let events = 0;
let source = null;
const series = { t: [], ref: [], pos: [], defl: [] };
let received = 0;
let currentTarget = null;

function push(p) {
  series.t.push(p.t_s);
  series.ref.push(p.ref_m);
  series.pos.push(p.base_m);
  series.defl.push(p.defl_m === null ? null : p.defl_m * 1000.0);
  if (series.t.length > MAX_POINTS) {
    for (const k of Object.keys(series)) series[k].shift();
  }
}

function onTelemetry(ev) {
  const msg = JSON.parse(ev.data);
  if (currentTarget !== msg.target) {  // one stage at a time on screen
    if (currentTarget !== null && wanted === null) return;
    currentTarget = msg.target;
  }
  for (const p of msg.points) push(p);
  received += msg.points.length;
  events += 1;
  document.body.dataset.points = String(received);
  document.body.dataset.events = String(events);
  if (events >= maxEvents && source !== null) {
    source.close();
    document.getElementById("state").textContent = "paused";
  }
  document.getElementById("count").textContent = String(received);
  document.getElementById("target").textContent = msg.target;
  const last = series.t[series.t.length - 1];
  document.getElementById("time").textContent = last.toFixed(2);
}

function range(values, from) {
  let lo = Infinity, hi = -Infinity;
  for (let i = from; i < values.length; i++) {
    const v = values[i];
    if (v === null || v === undefined) continue;
    if (v < lo) lo = v;
    if (v > hi) hi = v;
  }
  if (!isFinite(lo)) { lo = -1; hi = 1; }
  if (hi - lo < 1e-9) { lo -= 0.5; hi += 0.5; }
  const pad = 0.05 * (hi - lo);
  return [lo - pad, hi + pad];
}

function draw() {
  const cv = document.getElementById("plot");
  const g = cv.getContext("2d");
  const W = cv.width, H = cv.height, L = 60, R = 60, T = 10, B = 30;
  g.clearRect(0, 0, W, H);
  g.strokeStyle = "#888"; g.strokeRect(L, T, W - L - R, H - T - B);
  const n = series.t.length;
  if (n > 0) {
    const t1 = series.t[n - 1], t0 = t1 - WINDOW_S;
    let from = 0;
    while (from < n - 1 && series.t[from] < t0) from++;
    const [yl0, yl1] = range(series.ref.slice(from).concat(series.pos.slice(from)), 0);
    const [yr0, yr1] = range(series.defl, from);
    const x = (t) => L + (t - t0) / WINDOW_S * (W - L - R);
    const yl = (v) => T + (1 - (v - yl0) / (yl1 - yl0)) * (H - T - B);
    const yr = (v) => T + (1 - (v - yr0) / (yr1 - yr0)) * (H - T - B);
    const line = (vals, y, color, dash) => {
      g.strokeStyle = color; g.lineWidth = 2; g.setLineDash(dash || []); g.beginPath();
      let pen = false;
      for (let i = from; i < n; i++) {
        const v = vals[i];
        if (v === null || v === undefined) { pen = false; continue; }
        if (pen) g.lineTo(x(series.t[i]), y(v)); else g.moveTo(x(series.t[i]), y(v));
        pen = true;
      }
      g.stroke();
    };
    line(series.pos, yl, "#1f77b4");
    line(series.ref, yl, "#d62728", [6, 6]);  // dashed on top: both show where they agree
    line(series.defl, yr, "#2ca02c");
    g.setLineDash([]);
    g.fillStyle = "#222"; g.font = "12px sans-serif";
    g.fillText(yl1.toFixed(4) + " m", 2, T + 10);
    g.fillText(yl0.toFixed(4) + " m", 2, H - B);
    g.fillText(yr1.toFixed(2) + " mm", W - R + 4, T + 10);
    g.fillText(yr0.toFixed(2) + " mm", W - R + 4, H - B);
    g.fillText((t0).toFixed(1) + " s", L, H - 10);
    g.fillText((t1).toFixed(1) + " s", W - R - 40, H - 10);
  }
  requestAnimationFrame(draw);
}

let lost = 0;

function connect() {
  const url = "/telemetry/stream" + (wanted ? "?target=" + encodeURIComponent(wanted) : "");
  const es = new EventSource(url);
  source = es;
  es.addEventListener("telemetry", onTelemetry);
  // Points the host could not deliver (this page fell too far behind): counted, not hidden.
  es.addEventListener("gap", (ev) => {
    const gap = JSON.parse(ev.data);
    lost += gap.lost_points || 0;
    document.getElementById("lost").textContent = String(lost);
  });
  es.onopen = () => { document.getElementById("state").textContent = "live"; };
  es.onerror = () => { document.getElementById("state").textContent = "reconnecting"; };
}

connect();
requestAnimationFrame(draw);
