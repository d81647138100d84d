// Small DOM helpers, number formats, the message log and per-field errors.

export function $(sel, root = document) {
  return root.querySelector(sel);
}

export function $$(sel, root = document) {
  return Array.from(root.querySelectorAll(sel));
}

// el("td", {class: "num", title: "x"}, "text", child, ...)
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") node.className = v;
    else if (k === "dataset") Object.assign(node.dataset, v);
    else if (k.startsWith("on") && typeof v === "function") node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v === true ? "" : String(v));
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return node;
}

export function num(v, digits = 3, unit = "") {
  if (v === null || v === undefined || !Number.isFinite(Number(v))) return "–";
  return Number(v).toFixed(digits) + (unit ? " " + unit : "");
}

export function clock(epochS) {
  if (epochS === null || epochS === undefined) return "–";
  return new Date(epochS * 1000).toLocaleTimeString([], { hour12: false });
}

export function ago(seconds) {
  if (seconds === null || seconds === undefined || !Number.isFinite(seconds)) return "";
  if (seconds < 90) return `${seconds.toFixed(0)} s ago`;
  if (seconds < 5400) return `${(seconds / 60).toFixed(0)} min ago`;
  return `${(seconds / 3600).toFixed(1)} h ago`;
}

// The message log: every error any request met, and what the person's actions did.
export function log(text, kind = "info") {
  const box = $("#messages");
  const item = el("li", { class: kind }, el("time", {}, clock(Date.now() / 1000)), " ", text);
  box.prepend(item);
  while (box.children.length > 50) box.lastChild.remove();
  box.closest("details")?.setAttribute("open", "");
}

// Show an ApiError (or any Error): in the log, and next to the field it names when
// `form` has an error slot for it ([data-error-for=FIELD]); else in the form's own slot.
export function showError(err, context, form = null) {
  const where = err.method ? ` (${err.method} ${err.path}${err.status ? " → " + err.status : ""})` : "";
  const field = err.field ? ` [${err.field}]` : "";
  log(`${context}: ${err.type ? err.type + ": " : ""}${err.message}${field}${where}`, "error");
  if (form) {
    const slot = (err.field && form.querySelector(`[data-error-for="${CSS.escape(err.field)}"]`))
      || form.querySelector("[data-error-for='_form']");
    if (slot) {
      slot.textContent = err.message;
      slot.classList.add("shown");
      slot.dataset.source = err.status ? "host" : "page";
    }
  }
}

export function clearErrors(form) {
  for (const slot of $$("[data-error-for]", form)) {
    slot.textContent = "";
    slot.classList.remove("shown");
    delete slot.dataset.source;
  }
}

// Disable a control and say why (the reason is shown and is the control's tooltip).
export function enable(control, ok, why = "") {
  control.disabled = !ok;
  control.title = ok ? "" : why;
}
