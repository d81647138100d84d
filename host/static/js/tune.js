// Tune panel: POST /tune starts `lsctl tune` as a host job; GET /tune/{id}?since=N
// follows its progress lines; at the end, the result table and the report links.
import { get, post } from "./api.js";
import { state, emit } from "./state.js";
import { $, el, num, log, showError, clearErrors } from "./ui.js";

const POLL_MS = 500;
let following = null;
let shown = 0;

function loads(text, field) {
  const values = text.split(/[\s,;]+/).filter(Boolean).map(Number);
  if (values.some((v) => !(v > 0))) {
    const err = new Error(`${field}: give tip masses in kg, > 0, separated by commas`);
    err.field = field;
    throw err;
  }
  return values.length ? values : undefined;
}

function body(form) {
  const b = { target: state.selected, method: form.elements.method.value };
  const verify = loads(form.elements.verify_loads_kg.value, "verify_loads_kg");
  const modes = loads(form.elements.mode_loads_kg.value, "mode_loads_kg");
  if (verify) b.verify_loads_kg = verify;
  if (modes) b.mode_loads_kg = modes;
  b.measure_modes = !form.elements.table3.checked;
  b.step_test = form.elements.step_test.checked;
  b.sysid = form.elements.sysid.checked;
  for (const k of ["pluck_m", "distance_m", "velocity_m_s", "dwell_s"]) {
    const v = form.elements[k].value.trim();
    if (v !== "") b[k] = Number(v);
  }
  return b;
}

function resultTable(job) {
  const r = job.result;
  const rows = (r.loads || []).map((l) => el("tr", {},
    el("td", { class: "num" }, num(l.tip_mass_kg, 3)),
    el("td", { class: "num" }, num(l.unshaped_vibration_m * 1000, 2)),
    el("td", { class: "num" }, num(l.shaped_vibration_m * 1000, 2)),
    el("td", { class: "num" }, num(l.reduction_pct, 1))));
  const shaper = r.shaper || {};
  return el("div", { id: "tune-table" },
    el("p", {}, `shaper ${shaper.name ?? "–"}: `,
      (shaper.modes || []).map((m) => `${(m.method || "").toUpperCase()} ${num(m.damped_freq_hz, 3)} Hz ζ ${m.zeta}`).join(" ⊗ "),
      shaper.duration_s !== undefined ? `, ${num(shaper.duration_s * 1000, 0)} ms` : "",
      ` · modes: ${r.modes_source || "–"}`),
    el("table", { class: "grid" },
      el("thead", {}, el("tr", {}, el("th", {}, "tip mass [kg]"), el("th", {}, "unshaped [mm]"),
        el("th", {}, "shaped [mm]"), el("th", {}, "reduction [%]"))),
      el("tbody", {}, ...rows)));
}

function links(job) {
  const files = job.files.map((f) => el("a", { href: `/tune/${job.id}/files/${encodeURIComponent(f)}`, target: "_blank" }, f));
  const runs = job.runs.map((id) => el("a", { href: `/runs/${encodeURIComponent(id)}/report`, target: "_blank",
    title: "the run's report (make it from the runs table if it is missing)" }, id));
  return el("div", { class: "links" },
    files.length ? el("p", {}, "files: ", ...files.flatMap((a) => [a, " "])) : null,
    runs.length ? el("p", {}, "runs: ", ...runs.flatMap((a) => [a, " "])) : null);
}

async function follow(id) {
  following = id;
  shown = 0;
  $("#tune-log").textContent = "";
  $("#tune-result").replaceChildren();
  $("#tune-cancel").hidden = false;
  while (following === id) {
    let job;
    try {
      job = await get(`/tune/${id}?since=${shown}`);
    } catch (err) {
      showError(err, `tune job ${id}`, $("#tune-form"));
      await new Promise((r) => setTimeout(r, 2000));
      continue;
    }
    const logBox = $("#tune-log");
    for (const line of job.lines) logBox.textContent += line.text + "\n";
    if (job.lines.length) logBox.scrollTop = logBox.scrollHeight;
    shown += job.lines.length;
    const st = $("#tune-state");
    st.textContent = `job ${job.id} on ${job.target}: ${job.state}`;
    st.dataset.state = job.state;
    if (!["queued", "running"].includes(job.state)) {
      $("#tune-cancel").hidden = true;
      const parts = [];
      if (job.result) parts.push(resultTable(job));
      if (job.error) {
        parts.push(el("p", { class: "error shown" }, `${job.error.type}: ${job.error.message}`));
        log(`tune job ${job.id} ${job.state}: ${job.error.message}`, "error");
      } else {
        log(`tune job ${job.id} ${job.state}`);
      }
      parts.push(links(job));
      $("#tune-result").replaceChildren(...parts);
      following = null;
      emit("runs-changed", null);
      emit("registry-changed", null);
      return;
    }
    await new Promise((r) => setTimeout(r, POLL_MS));
  }
}

export function start() {
  const form = $("#tune-form");
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    clearErrors(form);
    try {
      const reply = await post("/tune", body(form));
      log(`tune job ${reply.id} started on ${reply.target}`);
      follow(reply.id);
    } catch (err) {
      showError(err, "tune", form);
    }
  });
  $("#tune-cancel").addEventListener("click", async () => {
    if (!following) return;
    try {
      await post(`/tune/${following}/cancel`);
      log(`tune job ${following}: cancel asked (the move in progress is stopped)`);
    } catch (err) {
      showError(err, "cancel tune", form);
    }
  });
  // A job started earlier (from another tab, or before a reload): follow it.
  get("/tune").then((reply) => {
    const jobs = reply.jobs;
    const running = jobs.find((j) => ["queued", "running"].includes(j.state));
    if (running) follow(running.id);
    else if (jobs.length) follow(jobs[jobs.length - 1].id);
  }).catch((err) => showError(err, "tune jobs", form));
}
