// Live plot of GET /telemetry/stream (Server-Sent Events) with uPlot: reference, base,
// tip deflection and command of the selected target, the last WINDOW_S seconds.
// ?target=ID pins the plot to one stage; ?events=N closes the stream after N events
// (a still picture, e.g. for a screenshot). The gap and lost counters count points
// the host could not deliver to this page (event: gap).
import { state, on } from "./state.js";
import { $, log } from "./ui.js";
import { renderPosition } from "./targets.js";

const WINDOW_S = 10;
const MAX_POINTS = 5000; // per series: bounded memory (100 s at 50 Hz)
const params = new URLSearchParams(location.search);
const pinned = params.get("target");
const maxEvents = params.has("events") ? Number(params.get("events")) : Infinity;

export const COLOURS = { ref: "#d62728", base: "#1f77b4", defl: "#2ca02c", u: "#9467bd" };

const data = [[], [], [], [], []]; // t_s, ref_m, base_m, defl [mm], u_v
let chart = null;
let source = null;
let events = 0;
let received = 0;
let lost = 0;
let gaps = 0;
let plotted = null; // the stage on screen
let dirty = false;

function text(id, value) {
  const node = document.getElementById(id);
  if (node) node.textContent = value;
}

function clear() {
  for (const column of data) column.length = 0;
  dirty = true;
}

function wanted() {
  return pinned || state.selected;
}

function onTelemetry(ev) {
  const msg = JSON.parse(ev.data);
  const pts = msg.points || [];
  if (pts.length) {
    const last = pts[pts.length - 1];
    state.livePosition[msg.target] = { t_s: last.t_s, base_m: last.base_m };
    renderPosition(msg.target);
  }
  events += 1;
  document.body.dataset.events = String(events);
  if (events >= maxEvents && source !== null) {
    source.close();
    text("live-state", "paused");
  }
  const want = wanted();
  if (want === null) return;
  if (msg.target !== want) return;
  if (plotted !== want) {
    plotted = want;
    clear();
  }
  for (const p of pts) {
    data[0].push(p.t_s);
    data[1].push(p.ref_m);
    data[2].push(p.base_m);
    data[3].push(p.defl_m === null || p.defl_m === undefined ? null : p.defl_m * 1000.0);
    data[4].push(p.u_v === undefined ? null : p.u_v);
  }
  const extra = data[0].length - MAX_POINTS;
  if (extra > 0) for (const column of data) column.splice(0, extra);
  received += pts.length;
  document.body.dataset.points = String(received);
  text("live-count", String(received));
  text("live-target", msg.target);
  if (data[0].length) text("live-time", data[0][data[0].length - 1].toFixed(2));
  dirty = true;
}

function draw() {
  if (dirty && chart) {
    dirty = false;
    const n = data[0].length;
    chart.setData(data, true);
    if (n) {
      const t1 = data[0][n - 1];
      chart.setScale("x", { min: t1 - WINDOW_S, max: t1 });
    }
  }
  requestAnimationFrame(draw);
}

// Tick labels with as many decimals as the tick spacing needs (uPlot's default rounds
// a sub-millimetre range to "-0").
export function ticks(u, splits) {
  const step = splits.length > 1 ? Math.abs(splits[1] - splits[0]) : 1;
  const digits = step > 0 ? Math.min(8, Math.max(0, -Math.floor(Math.log10(step)))) : 3;
  return splits.map((v) => (v === null ? "" : v.toFixed(digits)));
}

function makeChart() {
  const box = $("#live-plot");
  const width = Math.max(300, box.clientWidth);
  const opts = {
    width,
    height: 340,
    scales: { x: { time: false }, m: {}, mm: {}, V: {} },
    series: [
      { label: "t [s]", value: (u, v) => (v === null || v === undefined ? "–" : v.toFixed(3)) },
      { label: "reference ref_m [m]", scale: "m", stroke: COLOURS.ref, width: 2, dash: [6, 6] },
      { label: "base base_m [m]", scale: "m", stroke: COLOURS.base, width: 2 },
      { label: "tip deflection defl_m [mm]", scale: "mm", stroke: COLOURS.defl, width: 2 },
      { label: "command u_v [V]", scale: "V", stroke: COLOURS.u, width: 1 },
    ],
    axes: [
      { label: "target time [s]" },
      { scale: "m", label: "position [m]", values: ticks, size: 70 },
      { scale: "mm", side: 1, label: "deflection [mm]", grid: { show: false }, values: ticks },
      { scale: "V", side: 1, label: "command [V]", grid: { show: false }, values: ticks },
    ],
    legend: { live: true },
  };
  chart = new uPlot(opts, data, box);
  new ResizeObserver(() => {
    const w = Math.max(300, box.clientWidth);
    if (Math.abs(w - chart.width) > 2) chart.setSize({ width: w, height: 340 });
  }).observe(box);
}

function connect() {
  const url = "/telemetry/stream" + (pinned ? "?target=" + encodeURIComponent(pinned) : "");
  const es = new EventSource(url);
  source = es;
  es.addEventListener("telemetry", onTelemetry);
  es.addEventListener("gap", (ev) => {
    const gap = JSON.parse(ev.data);
    lost += gap.lost_points || 0;
    gaps += 1;
    text("live-lost", String(lost));
    text("live-gaps", String(gaps));
  });
  es.onopen = () => text("live-state", "live");
  es.onerror = () => {
    // EventSource reconnects by itself (sending Last-Event-ID); say so rather than hide it.
    text("live-state", es.readyState === EventSource.CLOSED ? "closed" : "reconnecting");
    if (events === 0) log("telemetry stream: cannot connect (retrying)", "error");
  };
}

export function start() {
  if (typeof uPlot === "undefined") {
    log("the plot library (static/vendor/uplot) did not load: no live plot", "error");
    return;
  }
  makeChart();
  on("selected", () => {
    if (!pinned) {
      plotted = null;
      clear();
    }
  });
  connect();
  requestAnimationFrame(draw);
}
