// Runs panel: the host's run store (GET /runs, GET /runs/{id}/meta), filter and sort,
// MCAP download, the report (made on demand: POST /runs/{id}/report), and the overlay
// of two runs' tip deflection aligned at the reference's arrival (GET /runs/{id}/series).
import { api, get, token } from "./api.js";
import { state, on } from "./state.js";
import { $, $$, el, num, clock, log, showError } from "./ui.js";
import { overlay } from "./charts.js";

const REFRESH_MS = 5000;
const meta = new Map(); // run id -> GET /runs/{id}/meta (a stored run never changes)
let runs = [];
let lastSignature = "";
let sortKey = "when";
let sortDir = -1;
const selected = new Set();

function vibration(run) {
  const m = run.metrics || {};
  return m.residual_vibration_m ?? m.residual_vibration_accel_m ?? null;
}

function moveText(mt) {
  const mv = mt?.move;
  if (!mv) return "–";
  const v = mv.velocity_m_s ? ` ${mv.velocity_m_s} m/s` : "";
  return `${mv.profile || "ramp"} → ${num(mv.position_m, 3)} m${v}`;
}

// The baseline of a shaped run: the newest unshaped run of the same stage with the same
// step length (within 1 mm, either direction) and tip mass (within 1 g), or the one chosen in the baseline menu.
function baselineOf(run, rows) {
  const chosen = $("#runs-baseline").value;
  if (chosen) return rows.find((r) => r.run.run_id === chosen) || null;
  if (!run.mt || !run.mt.shaper) return null;
  const step = run.run.metrics?.step_m;
  return rows.find((r) => r !== run && r.mt && !r.mt.shaper && r.run.stage_id === run.run.stage_id
    && step !== undefined && r.run.metrics?.step_m !== undefined
    && Math.abs(Math.abs(r.run.metrics.step_m) - Math.abs(step)) < 1e-3
    && Math.abs((r.mt.tip_mass_kg ?? 0) - (run.mt.tip_mass_kg ?? 0)) < 1e-3
    && vibration(r.run) > 0) || null;
}

function rowsOf() {
  const rows = runs.map((run) => ({ run, mt: meta.get(run.run_id) || null }));
  for (const r of rows) {
    const base = baselineOf(r, rows);
    const v = vibration(r.run);
    const vb = base ? vibration(base.run) : null;
    r.baseline = base && base !== r ? base.run.run_id : null;
    r.reduction = base && base !== r && v !== null && vb > 0 ? 100 * (1 - v / vb) : null;
  }
  return rows;
}

const COLUMNS = [
  ["sel", ""], ["id", "run"], ["when", "pulled"], ["tag", "tag"], ["move", "move"],
  ["shaped", "shaper"], ["tip", "tip mass [kg]"], ["vib", "residual vibration [mm]"],
  ["red", "reduction [%]"], ["dur", "duration [s]"], ["act", ""],
];

function sortValue(r, key) {
  switch (key) {
    case "id": return r.run.run_id;
    case "when": return r.run.pulled_s;
    case "tag": return r.run.tag || "";
    case "move": return r.mt?.move?.position_m ?? -Infinity;
    case "shaped": return r.mt?.shaper || "";
    case "tip": return r.mt?.tip_mass_kg ?? -Infinity;
    case "vib": return vibration(r.run) ?? -Infinity;
    case "red": return r.reduction ?? -Infinity;
    case "dur": return r.mt?.duration_s ?? -Infinity;
    default: return 0;
  }
}

async function openReport(runId, button) {
  const w = window.open("", "_blank"); // opened now: a pop-up after an await is blocked
  try {
    const info = await get(`/runs/${encodeURIComponent(runId)}`);
    if (!info.report.includes("report.html")) {
      button.textContent = "making report…";
      const row = rowsOf().find((r) => r.run.run_id === runId);
      const q = row && row.baseline ? `?baseline=${encodeURIComponent(row.baseline)}` : "";
      await api("POST", `/runs/${encodeURIComponent(runId)}/report${q}`);
      log(`report of ${runId} made${row && row.baseline ? " against " + row.baseline : ""}`);
      refresh();
    }
    if (w) w.location = `/runs/${encodeURIComponent(runId)}/report`;
  } catch (err) {
    if (w) w.close();
    showError(err, `report of ${runId}`, $("#runs-form"));
  } finally {
    button.textContent = "report";
  }
}

function render() {
  const filter = $("#runs-filter").value.trim().toLowerCase();
  const shaped = $("#runs-shaped").value;
  let rows = rowsOf();
  rows = rows.filter((r) => {
    if (shaped === "shaped" && !r.mt?.shaper) return false;
    if (shaped === "unshaped" && (!r.mt || r.mt.shaper)) return false;
    if (!filter) return true;
    const hay = [r.run.run_id, r.run.stage_id, r.run.tag, r.mt?.shaper, moveText(r.mt)].join(" ").toLowerCase();
    return hay.includes(filter);
  });
  rows.sort((a, b) => {
    const x = sortValue(a, sortKey), y = sortValue(b, sortKey);
    return (x < y ? -1 : x > y ? 1 : 0) * sortDir;
  });
  const head = el("tr", {}, ...COLUMNS.map(([key, label]) => el("th", {
    dataset: { sort: key }, class: key === sortKey ? (sortDir > 0 ? "asc" : "desc") : "",
    onclick: key === "sel" || key === "act" ? null : () => {
      sortDir = key === sortKey ? -sortDir : -1;
      sortKey = key;
      render();
    },
  }, label)));
  const body = rows.map((r) => {
    const id = r.run.run_id;
    const vib = vibration(r.run);
    const report = el("button", { type: "button", class: "small", onclick: (ev) => openReport(id, ev.currentTarget),
      title: r.run.report.includes("report.html") ? "open the report" : "make the report (needs the token), then open it" }, "report");
    if (!r.run.report.includes("report.html") && !token()) {
      report.disabled = true;
      report.title = "no report yet; making one needs the host's token";
    }
    return el("tr", { dataset: { run: id } },
      el("td", {}, el("input", { type: "checkbox", checked: selected.has(id), "aria-label": `select ${id}`,
        onchange: (ev) => {
          if (ev.target.checked) selected.add(id); else selected.delete(id);
          updateOverlayButton();
        } })),
      el("td", { class: "id", title: id }, id),
      el("td", {}, clock(r.run.pulled_s)),
      el("td", {}, r.run.tag || ""),
      el("td", {}, moveText(r.mt)),
      el("td", {}, r.mt ? (r.mt.shaper || el("span", { class: "muted" }, "unshaped")) : "…"),
      el("td", { class: "num" }, num(r.mt?.tip_mass_kg, 3)),
      el("td", { class: "num" }, vib === null ? "–" : num(vib * 1000, 2)),
      el("td", { class: "num", title: r.baseline ? `against ${r.baseline}` : "no unshaped baseline of the same step and tip mass" },
        r.reduction === null ? "–" : num(r.reduction, 1)),
      el("td", { class: "num" }, num(r.mt?.duration_s, 2)),
      el("td", { class: "act" }, el("a", { href: `/runs/${encodeURIComponent(id)}/mcap`, download: `${id}.mcap` }, "MCAP"), " ", report));
  });
  $("#runs-table").replaceChildren(el("thead", {}, head), el("tbody", {}, ...body));
  $("#runs-count").textContent = `${rows.length} of ${runs.length} runs`;
  const base = $("#runs-baseline");
  const keep = base.value;
  const unshaped = rowsOf().filter((r) => r.mt && !r.mt.shaper);
  base.replaceChildren(el("option", { value: "" }, "auto (same step and tip mass, unshaped)"),
    ...unshaped.map((r) => el("option", { value: r.run.run_id }, `${r.run.run_id} ${r.run.tag || ""}`)));
  base.value = unshaped.some((r) => r.run.run_id === keep) ? keep : "";
  updateOverlayButton();
}

function updateOverlayButton() {
  for (const id of [...selected]) if (!runs.some((r) => r.run_id === id)) selected.delete(id);
  const b = $("#overlay-btn");
  b.disabled = selected.size !== 2;
  b.title = selected.size === 2 ? "" : `select two runs (${selected.size} selected)`;
}

async function showOverlay() {
  const ids = [...selected];
  try {
    const series = await Promise.all(ids.map((id) => get(`/runs/${encodeURIComponent(id)}/series?max_points=3000`)));
    const box = $("#overlay-plot");
    box.hidden = false;
    overlay(box, series);
    box.dataset.runs = ids.join(",");
    const notes = series.map((s) => `${s.run_id}: ${s.aligned_at === "ref_arrival" ? "aligned at arrival" : "no arrival (aligned at start)"}, ${s.deflection_source || "no deflection"}`);
    $("#overlay-note").textContent = notes.join(" · ");
  } catch (err) {
    showError(err, "overlay", $("#runs-form"));
  }
}

export async function refresh() {
  try {
    const reply = await get("/runs");
    runs = reply.runs;
    const missing = runs.filter((r) => !meta.has(r.run_id));
    for (let i = 0; i < missing.length; i += 4) {
      const got = await Promise.allSettled(missing.slice(i, i + 4).map((r) => get(`/runs/${encodeURIComponent(r.run_id)}/meta`)));
      got.forEach((g, j) => {
        if (g.status === "fulfilled") meta.set(missing[i + j].run_id, g.value);
        else {
          meta.set(missing[i + j].run_id, null); // shown once, not asked again every 5 s
          showError(g.reason, `run ${missing[i + j].run_id}`, $("#runs-form"));
        }
      });
    }
    // Redraw only when something changed: a redraw under the person's pointer loses clicks.
    // A run is listed as soon as it is pulled and gets its metrics a moment later: both count.
    const signature = JSON.stringify(runs.map((r) => [r.run_id, r.report, meta.has(r.run_id), r.metrics]));
    if (signature !== lastSignature) render();
    lastSignature = signature;
  } catch (err) {
    showError(err, "runs", $("#runs-form"));
  }
}

async function loop() {
  await refresh();
  setTimeout(loop, REFRESH_MS);
}

export function start() {
  $("#runs-filter").addEventListener("input", render);
  $("#runs-shaped").addEventListener("change", render);
  $("#runs-baseline").addEventListener("change", render);
  $("#runs-refresh").addEventListener("click", refresh);
  $("#overlay-btn").addEventListener("click", showOverlay);
  on("runs-changed", refresh);
  loop();
}
