// uPlot charts other than the live plot: a shaper's impulses and V(f, ζ), run overlays.
/* global uPlot */

const PALETTE = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b"];

function width(box) {
  return Math.max(260, box.clientWidth || 400);
}

// Replace the chart in `box` (keeps one chart per box; resizes with it).
function place(box, opts, data) {
  if (box._chart) box._chart.destroy();
  box.replaceChildren();
  const chart = new uPlot({ width: width(box), ...opts }, data, box);
  box._chart = chart;
  if (!box._observer) {
    box._observer = new ResizeObserver(() => {
      const c = box._chart;
      if (c && Math.abs(width(box) - c.width) > 2) c.setSize({ width: width(box), height: c.height });
    });
    box._observer.observe(box);
  }
  return chart;
}

// Impulses as stems: amplitude against time [s].
export function impulses(box, items) {
  const t = [], a = [];
  for (const imp of items) {
    t.push(imp.time_s, imp.time_s, imp.time_s);
    a.push(0, imp.amplitude, null);
  }
  return place(box, {
    height: 160,
    title: "impulses",
    scales: { x: { time: false }, y: { range: (u, lo, hi) => [0, Math.max(hi, 0.01) * 1.1] } },
    series: [
      { label: "t [s]" },
      { label: "amplitude", stroke: PALETTE[0], width: 3, spanGaps: false,
        points: { show: (u, si, i0, i1) => true, size: 6, fill: PALETTE[0] } },
    ],
    axes: [{ label: "time [s]" }, { label: "amplitude [-]" }],
    legend: { show: false },
  }, [t, a]);
}

// The sensitivity curve V(f) [%] for each damping ratio the host computed.
export function sensitivity(box, sens) {
  const curves = sens.curves || [];
  const data = [sens.freq_hz, ...curves.map((c) => c.v.map((v) => (v === null ? null : 100 * v)))];
  return place(box, {
    height: 200,
    title: "residual vibration V(f, ζ)",
    scales: { x: { time: false }, y: {} },
    series: [
      { label: "f [Hz]" },
      ...curves.map((c, i) => ({ label: `ζ = ${c.zeta}`, stroke: PALETTE[i % PALETTE.length], width: 2 })),
    ],
    axes: [{ label: "mode frequency [Hz]" }, { label: "V [%]" }],
  }, data);
}

// Tip deflection [mm] of several runs on one time axis (t = 0: each run's arrival).
export function overlay(box, runs) {
  const joined = uPlot.join(runs.map((r) => [r.t_s, r.tip_deflection_m.map((v) => (v === null ? null : v * 1000))]));
  return place(box, {
    height: 300,
    title: "tip deflection past the final position, t = 0 at the reference's arrival",
    scales: { x: { time: false }, y: {} },
    series: [
      { label: "t from arrival [s]" },
      ...runs.map((r, i) => ({
        label: `${r.run_id} (${r.shaper || "unshaped"})`, stroke: PALETTE[i % PALETTE.length],
        width: 2, spanGaps: true,
      })),
    ],
    axes: [{ label: "time from the reference's arrival [s]" }, { label: "tip deflection [mm]" }],
  }, joined);
}
