// The lsctl web console: plain ES modules, no build step. Every panel talks only to the
// host's REST API (anything here can be done with curl); the live plot reads the
// telemetry stream (EventSource on /telemetry/stream).
import { start as startTargets } from "./js/targets.js";
import { start as startControls } from "./js/controls.js";
import { start as startLive } from "./js/live.js";
import { start as startRuns } from "./js/runs.js";
import { start as startTune } from "./js/tune.js";
import { log } from "./js/ui.js";

window.addEventListener("unhandledrejection", (ev) => {
  log(`unexpected error: ${ev.reason && ev.reason.message ? ev.reason.message : ev.reason}`, "error");
});
window.addEventListener("error", (ev) => {
  // A benign browser notice (a chart resized within a resize callback), not a failure.
  if (/ResizeObserver loop/.test(ev.message)) return;
  log(`script error: ${ev.message}`, "error");
});

startTargets();
startControls();
startLive();
startRuns();
startTune();
document.body.dataset.ready = "1";
