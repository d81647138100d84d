// Targets panel: every target the host knows (GET /targets), the status of each online
// one (GET /status?target=ID), the host's lost-telemetry counts (GET /health).
import { get } from "./api.js";
import { state, emit, on, selectTarget } from "./state.js";
import { $, el, num, clock, ago, log } from "./ui.js";

const POLL_MS = 1000;
let lastProblem = "";

function problem(text) {
  const banner = $("#conn");
  banner.textContent = text;
  banner.hidden = !text;
  if (text && text !== lastProblem) log(text, "error"); // once per distinct problem
  lastProblem = text;
}

function row(label, ...value) {
  return el("div", { class: "kv" }, el("span", { class: "k" }, label), el("span", { class: "v" }, ...value));
}

function pct(t, key) {
  const p = (t && t[key]) || {};
  return `p50 ${num(p.p50, 0)} · p99 ${num(p.p99, 0)} · max ${num(p.max, 0)} µs`;
}

function card(t) {
  const st = state.status[t.id];
  const selected = t.id === state.selected;
  const node = el("article", {
    class: "target" + (selected ? " selected" : "") + (t.online ? "" : " offline"),
    dataset: { target: t.id, state: t.online ? (st?.state || t.state || "?") : "OFFLINE" },
    onclick: () => selectTarget(t.id),
  });
  const stateText = t.online ? (st?.state || t.state || "?") : "OFFLINE";
  node.append(el("header", {},
    el("h3", {}, t.id),
    el("span", { class: "badge state-" + stateText.toLowerCase(), "data-role": "state" }, stateText)));
  if (!t.online) {
    node.append(row("last seen", el("b", { "data-role": "last-seen" }, clock(t.since_s)),
      ` (${ago(Date.now() / 1000 - t.since_s)})`));
    if (t.reason) node.append(row("why", t.reason));
    if (t.position_m !== null && t.position_m !== undefined) node.append(row("last position", num(t.position_m, 4, "m")));
    return node;
  }
  const live = state.livePosition[t.id];
  const pos = live ? live.base_m : (st?.position_m ?? t.position_m);
  node.append(row("position", el("b", { "data-role": "position", class: "num" }, num(pos, 4, "m"))));
  if (st?.fault) {
    const f = st.fault;
    const ageS = st.t_s !== undefined && f.t_s !== undefined ? st.t_s - f.t_s : null;
    const since = ageS === null ? "" : ` since ${clock(Date.now() / 1000 - ageS)} (${ago(ageS)})`;
    node.append(el("div", { class: "fault", "data-role": "fault" },
      el("b", {}, f.code || "fault"), ": ", f.message || "", since));
  }
  if (st?.move) {
    node.append(row("move", el("span", { "data-role": "move" }, st.move.move_id || st.move.id || "running", " ",
      st.move.profile || "")));
  }
  const timing = st?.timing || {};
  node.append(row("lateness", el("span", { "data-role": "lateness" }, pct(timing, "lateness_us"))));
  node.append(row("TET", el("span", { "data-role": "tet" }, pct(timing, "tet_us"))));
  node.append(row("overruns", el("span", { "data-role": "overruns" },
    `${timing.overruns ?? "–"} of ${timing.ticks ?? "–"} ticks`)));
  const a = st?.active || t.active || {};
  node.append(row("active", el("span", { "data-role": "active" },
    `controller ${a.controller ?? "–"} · shaper `, el("b", { "data-role": "active-shaper" }, a.shaper ?? "none"),
    ` · plant ${a.plant ?? "–"} · limits ${a.limits ?? "–"}`)));
  const lim = st?.limits_file || st?.limits;
  if (lim) {
    node.append(row("limits", `travel ${num(lim.travel_min_m, 3)} … ${num(lim.travel_max_m, 3)} m · ` +
      `v ≤ ${num(lim.velocity_max_m_s, 2)} m/s · a ≤ ${num(lim.accel_max_m_s2, 1)} m/s² · ` +
      `u ≤ ${num(lim.output_limit_v, 1)} V`));
  }
  const hostLost = state.health?.telemetry_lost?.[t.id];
  const targetLost = st?.telemetry?.lost;
  node.append(row("telemetry lost", el("span", { "data-role": "telemetry-lost" },
    `${hostLost ?? "–"} at the host · ${targetLost ?? "–"} at the target`)));
  if (st?.recorder && st.recorder.ok === false) {
    node.append(el("div", { class: "fault" }, "recorder: ", st.recorder.error || "not ok"));
  }
  return node;
}

export function render() {
  const list = $("#target-list");
  list.replaceChildren(...state.targets.map(card));
  if (!state.targets.length) list.append(el("p", { class: "muted" }, "No target has been seen yet."));
  const online = state.targets.filter((t) => t.online).length;
  $("#targets-summary").textContent = `${online} online of ${state.targets.length}`;
}

// Only the position text: called on every telemetry batch, cheaper than a re-render.
export function renderPosition(id) {
  const node = document.querySelector(`article.target[data-target="${CSS.escape(id)}"] [data-role=position]`);
  const live = state.livePosition[id];
  if (node && live) node.textContent = num(live.base_m, 4, "m");
}

export async function refresh() {
  try {
    const [targets, health] = await Promise.all([get("/targets"), get("/health")]);
    state.targets = targets.targets;
    state.health = health;
    $("#host-id").textContent = `${health.host_id} · v${health.version}`;
    const online = state.targets.filter((t) => t.online);
    const replies = await Promise.allSettled(
      online.map((t) => get(`/status?target=${encodeURIComponent(t.id)}`)));
    const failed = [];
    replies.forEach((r, i) => {
      if (r.status === "fulfilled") state.status[online[i].id] = r.value;
      else failed.push(`${online[i].id}: ${r.reason.message}`);
    });
    if (state.selected === null || !state.targets.some((t) => t.id === state.selected)) {
      const first = online[0] || state.targets[0];
      if (first) selectTarget(first.id);
    }
    problem(failed.length ? `status not available: ${failed.join("; ")}` : "");
    render();
    emit("status", state);
  } catch (err) {
    problem(`host not reachable or refusing (${err.message}); retrying every ${POLL_MS / 1000} s`);
  }
}

async function loop() {
  await refresh();
  setTimeout(loop, POLL_MS);
}

export function start() {
  on("selected", render);
  loop();
}
