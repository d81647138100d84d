// Controls: the token, E-stop, move, stop, reset, deploy (with the shaper's impulses and
// sensitivity shown first) and YAML upload. Only REST calls; every error is shown.
import { api, get, post, token, setToken, onToken } from "./api.js";
import { state, on, emit, limits, selectTarget } from "./state.js";
import { $, $$, el, num, log, showError, clearErrors, enable } from "./ui.js";
import { impulses, sensitivity } from "./charts.js";
import { refresh as refreshTargets } from "./targets.js";

const NO_TOKEN = "needs the host's token: enter it above (the host prints where it keeps it; " +
  "lsctl up: <data-dir>/host/token)";
const REGISTRY = ["controller", "shaper", "plant", "limits"];
// A kind's REST path: /controllers, /shapers, /plants, /limits.
const plural = (kind) => (kind.endsWith("s") ? kind : `${kind}s`);

function target() {
  return state.selected;
}

// ---------------------------------------------------------------- token

function setupToken() {
  const form = $("#token-form");
  form.addEventListener("submit", (ev) => {
    ev.preventDefault();
    const value = $("#token-input").value.trim();
    if (!value) return;
    setToken(value);
    $("#token-input").value = "";
    log("token kept for this tab (sessionStorage)");
  });
  $("#token-forget").addEventListener("click", () => {
    setToken(null);
    log("token forgotten");
  });
  onToken((t) => {
    $("#token-set").hidden = !t;
    form.hidden = !!t;
    for (const control of $$("[data-needs-token]")) enable(control, !!t, NO_TOKEN);
    for (const why of $$(".why-token")) why.hidden = !!t;
    updateTargetControls();
  });
}

// ---------------------------------------------------------------- target select

function updateTargetSelect() {
  const select = $("#ctl-target");
  const ids = state.targets.map((t) => t.id);
  const have = $$("option", select).map((o) => o.value);
  if (ids.join() !== have.join()) {
    select.replaceChildren(...state.targets.map((t) => el("option", { value: t.id }, t.id)));
  }
  for (const o of $$("option", select)) {
    const t = state.targets.find((x) => x.id === o.value);
    o.textContent = `${o.value} (${t.online ? (state.status[o.value]?.state || t.state) : "offline"})`;
  }
  if (state.selected !== null) select.value = state.selected;
}

function updateTargetControls() {
  const id = target();
  const t = state.targets.find((x) => x.id === id);
  const st = state.status[id];
  const why = $("#ctl-why-target");
  let reason = "";
  if (!t) reason = "no target selected";
  else if (!t.online) reason = `target ${id} is offline`;
  why.textContent = reason;
  why.hidden = !reason;
  for (const control of $$("[data-needs-target]")) {
    if (!token()) continue; // already disabled with the token's reason
    enable(control, !reason, reason);
  }
  const lim = limits(id);
  const hint = $("#move-limits");
  hint.textContent = lim
    ? `limits of ${id}: travel ${num(lim.travel_min_m, 3)} … ${num(lim.travel_max_m, 3)} m, ` +
      `velocity ≤ ${num(lim.velocity_max_m_s, 2)} m/s, acceleration ≤ ${num(lim.accel_max_m_s2, 1)} m/s²`
    : "limits of the target: not known yet";
  $("#reset-btn").classList.toggle("attention", st?.state === "FAULT");
  const pos = $("#move-position");
  if (pos && st && !pos.dataset.touched && st.position_m !== null && st.position_m !== undefined) {
    pos.placeholder = `now ${num(st.position_m, 3)}`;
  }
}

// ---------------------------------------------------------------- e-stop, stop, reset

async function command(verb, button) {
  button.disabled = true;
  try {
    const body = verb === "estop" ? {} : { target: target() };
    const reply = await post(`/${verb}`, body);
    const what = reply.targets ? reply.targets.map((r) => `${r.target} → ${r.result.state || "ok"}`).join(", ")
      : `${reply.target} → ${reply.result.state || "ok"}`;
    log(`${verb}: ${what}`, verb === "estop" ? "warn" : "info");
    refreshTargets();
  } catch (err) {
    showError(err, verb, $("#state-form"));
  } finally {
    if (verb === "estop") button.disabled = false;
    else enable(button, !!token(), NO_TOKEN);
    updateTargetControls();
  }
}

// ---------------------------------------------------------------- move

function readNumber(form, name) {
  const input = form.elements[name];
  if (!input || input.value.trim() === "") return undefined;
  return Number(input.value);
}

// The page's own check against the target's limits: shown next to the field as you type
// and before sending. The host checks again and its answer is the one that counts: its
// error, naming the field, replaces the page's note.
export function checkMove(body, lim) {
  const problems = [];
  if (body.position_m === undefined || !Number.isFinite(body.position_m)) {
    problems.push(["position_m", "position_m is required (a number, m)"]);
  } else if (lim) {
    if (body.position_m > lim.travel_max_m) {
      problems.push(["position_m", `position_m ${body.position_m} exceeds the limit travel_max_m ${lim.travel_max_m}`]);
    } else if (body.position_m < lim.travel_min_m) {
      problems.push(["position_m", `position_m ${body.position_m} is below the limit travel_min_m ${lim.travel_min_m}`]);
    }
  }
  if (lim && body.velocity_m_s !== undefined && body.velocity_m_s > lim.velocity_max_m_s) {
    problems.push(["velocity_m_s", `velocity_m_s ${body.velocity_m_s} exceeds the limit velocity_max_m_s ${lim.velocity_max_m_s}`]);
  }
  if (lim && body.accel_m_s2 !== undefined && body.accel_m_s2 > lim.accel_max_m_s2) {
    problems.push(["accel_m_s2", `accel_m_s2 ${body.accel_m_s2} exceeds the limit accel_max_m_s2 ${lim.accel_max_m_s2}`]);
  }
  for (const k of ["velocity_m_s", "accel_m_s2", "tip_mass_kg"]) {
    if (body[k] !== undefined && !(body[k] > 0)) problems.push([k, `${k} must be > 0`]);
  }
  if (body.dwell_s !== undefined && !(body.dwell_s >= 0 && body.dwell_s <= 600)) {
    problems.push(["dwell_s", "dwell_s must be within [0, 600] s"]);
  }
  return problems;
}

function moveBody(form) {
  const body = { target: target(), position_m: readNumber(form, "position_m"), profile: form.elements.profile.value };
  for (const k of ["velocity_m_s", "accel_m_s2", "dwell_s", "tip_mass_kg"]) {
    const v = readNumber(form, k);
    if (v !== undefined) body[k] = v;
  }
  const tag = form.elements.tag.value.trim();
  if (tag) body.tag = tag;
  const shaper = form.elements.shaper.value;
  if (shaper && shaper !== "__active__" && shaper !== "__none__") body.shaper = shaper;
  return { body, clear: shaper === "__none__" };
}

function showChecks(form) {
  for (const slot of $$("[data-error-for]", form)) {
    if (slot.dataset.source !== "host") {
      slot.textContent = "";
      slot.classList.remove("shown");
    }
  }
  const { body } = moveBody(form);
  const problems = checkMove(body, limits());
  for (const [field, text] of problems) {
    const slot = form.querySelector(`[data-error-for="${field}"]`);
    if (slot) {
      slot.textContent = text;
      slot.classList.add("shown");
      slot.dataset.source = "page";
    }
  }
  return problems;
}

async function followMove(id) {
  const out = $("#move-result");
  for (;;) {
    let rec;
    try {
      rec = await get(`/moves/${encodeURIComponent(id)}`);
    } catch (err) {
      showError(err, `move ${id}`, $("#move-form"));
      return;
    }
    out.textContent = `move ${id}: ${rec.state}${rec.phase ? " (" + rec.phase + ")" : ""}`;
    out.dataset.state = rec.state;
    if (["done", "failed", "aborted"].includes(rec.state)) {
      const vib = rec.metrics?.residual_vibration_m ?? rec.metrics?.residual_vibration_accel_m;
      out.textContent += rec.state === "done"
        ? ` — residual vibration ${num(vib === undefined ? null : vib * 1000, 2, "mm")}, run ${rec.run_id}`
        : ` — ${rec.reason || rec.run_error || ""}`;
      log(out.textContent, rec.state === "done" ? "info" : "error");
      emit("runs-changed", rec.run_id);
      return;
    }
    await new Promise((r) => setTimeout(r, 300));
  }
}

function setupMove() {
  const form = $("#move-form");
  form.addEventListener("input", (ev) => {
    if (ev.target.name === "position_m") ev.target.dataset.touched = "1";
    showChecks(form);
  });
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    clearErrors(form);
    const problems = showChecks(form);
    const { body, clear } = moveBody(form);
    if (problems.some(([f]) => f !== "position_m" && f !== "velocity_m_s" && f !== "accel_m_s2")
        || body.position_m === undefined || !Number.isFinite(body.position_m)) {
      log(`move not sent: ${problems.map((p) => p[1]).join("; ")}`, "error");
      return; // malformed: nothing a host could accept
    }
    // Beyond a limit the page still asks the host, whose refusal (naming the field and the
    // bound) is the authoritative answer and is shown in place of the page's note.
    const button = $("#move-btn");
    button.disabled = true;
    try {
      if (clear && state.status[target()]?.active?.shaper) {
        await post("/deploy", { target: target(), clear_shaper: true });
        log(`deployed: no shaper on ${target()}`);
      }
      const rec = await post("/moves", body);
      log(`move ${rec.id} started on ${body.target}: ${body.profile} to ${body.position_m} m`);
      $("#move-result").textContent = `move ${rec.id}: ${rec.state}`;
      followMove(rec.id);
    } catch (err) {
      showError(err, "move", form);
      $("#move-result").textContent = "move refused by the host";
      $("#move-result").dataset.state = "refused";
    } finally {
      enable(button, !!token(), NO_TOKEN);
      updateTargetControls();
    }
  });
}

// ---------------------------------------------------------------- registry: deploy, upload

async function loadRegistry() {
  const lists = await Promise.allSettled(REGISTRY.map((k) => get(`/${plural(k)}`)));
  lists.forEach((r, i) => {
    const kind = REGISTRY[i];
    if (r.status === "rejected") {
      showError(r.reason, `list of ${plural(kind)}`, $("#deploy-form"));
      return;
    }
    const names = r.value.items.map((it) => it.name);
    const select = $(`#deploy-${kind}`);
    const keep = select.value;
    select.replaceChildren(el("option", { value: "" }, "— keep the active one —"),
      ...names.map((n) => el("option", { value: n }, n)));
    if (names.includes(keep)) select.value = keep;
    if (kind === "shaper") {
      const ms = $("#move-shaper");
      const keepMove = ms.value;
      ms.replaceChildren(el("option", { value: "__active__" }, "as deployed"),
        el("option", { value: "__none__" }, "none (unshaped)"),
        ...names.map((n) => el("option", { value: n }, n)));
      ms.value = keepMove && $$("option", ms).some((o) => o.value === keepMove) ? keepMove : "__active__";
    }
  });
}

async function previewShaper(name) {
  const box = $("#shaper-preview");
  box.dataset.shaper = name || "";
  if (!name) {
    box.hidden = true;
    return;
  }
  try {
    const doc = await get(`/shapers/${encodeURIComponent(name)}`);
    box.hidden = false;
    $("#shaper-summary").textContent = `${doc.name}: ${doc.impulses.length} impulses over ` +
      `${num(doc.duration_s * 1000, 0, "ms")}; modes ` +
      doc.modes.map((m) => `${m.method.toUpperCase()} ${num(m.damped_freq_hz, 3)} Hz ζ ${m.zeta}` +
        (m.insensitivity_5pct !== undefined ? ` (5 % insensitivity ${num(100 * m.insensitivity_5pct, 0)} %)` : "")).join(", ");
    impulses($("#shaper-impulses"), doc.impulses);
    sensitivity($("#shaper-sensitivity"), doc.sensitivity);
    box.dataset.ready = name;
  } catch (err) {
    box.hidden = true;
    showError(err, `shaper ${name}`, $("#deploy-form"));
  }
}

function setupDeploy() {
  const form = $("#deploy-form");
  $("#deploy-shaper").addEventListener("change", (ev) => {
    if (ev.target.value) form.elements.clear_shaper.checked = false;
    previewShaper(ev.target.value);
  });
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    clearErrors(form);
    const body = { target: target() };
    for (const kind of REGISTRY) {
      const v = form.elements[kind].value;
      if (v) body[kind] = v;
    }
    if (form.elements.clear_shaper.checked) body.clear_shaper = true;
    const button = $("#deploy-btn");
    button.disabled = true;
    try {
      const reply = await post("/deploy", body);
      const a = reply.active || {};
      const text = `deployed on ${reply.target}: controller ${a.controller ?? "–"}, shaper ${a.shaper ?? "none"}, plant ${a.plant ?? "–"}, limits ${a.limits ?? "–"}`;
      $("#deploy-result").textContent = text;
      log(text);
      refreshTargets();
    } catch (err) {
      showError(err, "deploy", form);
    } finally {
      enable(button, !!token(), NO_TOKEN);
      updateTargetControls();
    }
  });
  $("#deploy-reload").addEventListener("click", () => loadRegistry());
}

// Documents of a YAML file (split at "---" lines) with the kind each names.
export function splitDocuments(text) {
  return text.split(/^---[ \t]*$/m).map((d) => d.trim()).filter((d) => d.replace(/#.*$/gm, "").trim())
    .map((d) => ({ text: d, kind: (d.match(/^kind:\s*["']?([A-Za-z]+)/m) || [])[1] || null }));
}

function setupUpload() {
  const form = $("#upload-form");
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    clearErrors(form);
    const file = form.elements.file.files[0];
    if (!file) {
      showError({ message: "choose a YAML file first", field: "file" }, "upload", form);
      return;
    }
    const docs = splitDocuments(await file.text());
    const fallback = form.elements.kind.value;
    const results = [];
    for (const [i, doc] of docs.entries()) {
      const kind = doc.kind || fallback;
      if (!REGISTRY.includes(kind)) {
        showError({ message: `${file.name}: document ${i} has kind ${doc.kind ?? "(none)"}; the registry takes ${REGISTRY.join(", ")} (or choose the kind)`, field: "kind" }, "upload", form);
        continue;
      }
      try {
        const r = await api("POST", `/${plural(kind)}`, { body: doc.text, contentType: "application/yaml" });
        results.push(`${r.kind} ${r.name} (${r.created ? "new" : "replaced"})`);
      } catch (err) {
        showError(err, `upload of ${file.name} document ${i} (${kind})`, form);
      }
    }
    if (results.length) {
      $("#upload-result").textContent = `uploaded: ${results.join(", ")}`;
      log(`uploaded ${results.join(", ")}`);
      loadRegistry();
    }
  });
}

export function start() {
  setupToken();
  $("#estop-btn").addEventListener("click", (ev) => command("estop", ev.currentTarget));
  $("#stop-btn").addEventListener("click", (ev) => command("stop", ev.currentTarget));
  $("#reset-btn").addEventListener("click", (ev) => command("reset", ev.currentTarget));
  $("#ctl-target").addEventListener("change", (ev) => selectTarget(ev.target.value));
  setupMove();
  setupDeploy();
  setupUpload();
  on("status", () => {
    updateTargetSelect();
    updateTargetControls();
  });
  on("selected", () => {
    updateTargetSelect();
    updateTargetControls();
  });
  on("registry-changed", loadRegistry);
  loadRegistry();
}
