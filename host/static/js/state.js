// What the panels share: the targets the host knows, their last status, the selected one.

const subscribers = new Map();

export const state = {
  targets: [],            // GET /targets
  status: {},             // stage id -> GET /status?target=ID
  health: null,           // GET /health
  selected: null,         // the stage the controls, the plot and the runs act on
  livePosition: {},       // stage id -> {t_s, base_m} from the telemetry stream
};

export function on(topic, fn) {
  if (!subscribers.has(topic)) subscribers.set(topic, new Set());
  subscribers.get(topic).add(fn);
}

export function emit(topic, value) {
  for (const fn of subscribers.get(topic) || []) fn(value);
}

export function selectTarget(id) {
  if (state.selected === id) return;
  state.selected = id;
  emit("selected", id);
}

// The limits the selected target runs with (from its status), or null.
export function limits(id = state.selected) {
  const st = state.status[id];
  return (st && (st.limits_file || st.limits)) || null;
}
