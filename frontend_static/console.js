// needlebench operator console: REST for commands, /ws/telemetry for live state (the DOM
// helpers $, text, sayIn, el are dom.js's).
"use strict";

const PLOT_WINDOW_S = 20;
// one row per telemetry message: [t, reference, measured, true, error, u_c, u_d, tendon +, tendon -]
const history = [];
let socket = null;
let reconnectDelay = 250;

function fmt(v, digits = 2, unit = "") {
  return v === null || v === undefined || Number.isNaN(v) ? "—" : `${v.toFixed(digits)}${unit}`;
}

// JSON in and out; a string body goes as it is, with the given content type (a CSV table)
async function api(method, path, body, contentType = "application/json") {
  const raw = typeof body === "string";
  const res = await fetch(path, {
    method,
    headers: body !== undefined ? { "Content-Type": contentType } : {},
    body: body === undefined ? undefined : (raw ? body : JSON.stringify(body)),
  });
  let data = null;
  try { data = await res.json(); } catch (_) { data = null; }
  if (!res.ok) {
    let detail = data && data.detail !== undefined ? data.detail : res.statusText;
    if (Array.isArray(detail)) {
      detail = detail.map((d) => {
        const where = (d.loc || []).slice(1).join(".");
        return where ? `${where}: ${d.msg}` : d.msg;
      }).join("; ");
    }
    const err = new Error(`${res.status}: ${detail}`);
    err.status = res.status;
    err.detail = String(detail);
    throw err;
  }
  return data;
}

const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

function say(message, isError = false) {
  const el = $("form-message");
  el.textContent = message;
  el.classList.toggle("error", isError);
}

function renderDevices(devices) {
  const body = $("devices").querySelector("tbody");
  const rows = devices.map((d) => {
    const link = d.connected ? (d.error ? "error" : "connected") : "disconnected";
    return `<tr data-device="${d.name}"><td>${d.name}</td><td>${d.kind}</td><td>${d.backend}</td>` +
      `<td class="${d.connected && !d.error ? "up" : "down"}" title="${d.error || ""}">${link}</td>` +
      `<td class="num rate">${d.rate_hz.toFixed(1)}</td><td class="num">${d.drops}</td></tr>`;
  }).join("");
  if (body.innerHTML !== rows) body.innerHTML = rows;
}

// ---- Drives: one row per motor axis, built once and updated in place from telemetry (so the
// jog and move inputs keep what the operator typed, and focus, at 30 Hz).

const axisRows = new Map();   // name -> {row, cells, buttons, inputs, axis}
let lastControllerState = "unknown";

const AXIS_ACTIONS = [
  ["enable", "Enable", "power the drive (CiA 402 to operation enabled), holding where it stands"],
  ["disable", "Disable", "remove motor power (the lead screw is self-locking: nothing moves)"],
  ["home", "Home", "start homing as the bench file configures it"],
  ["reset", "Reset fault", "CiA 402 fault reset: back to switch on disabled if the cause is gone"],
  ["quick-stop", "Quick stop", "brake on the quick-stop ramp, then remove power"],
];

function hex(code) {
  return `0x${code.toString(16).toUpperCase().padStart(4, "0")}`;
}

function limitText(v) {
  return v === null || v === undefined ? "—" : String(Number(v.toFixed(3)));
}

function buildAxisRow(a) {
  const unit = a.unit || "";
  const step = unit === "deg" ? "1" : "0.1";
  const cells = {
    name: el("td", { class: "name" }, el("strong", {}, a.name), " ",
      el("span", { class: "role muted" }), " ", el("span", { class: "badge", hidden: "" }, "controller")),
    state: el("td", { class: "state" }),
    mode: el("td", { class: "mode" }),
    position: el("td", { class: "num position", title: "software limits in the axis unit" },
      el("span", { class: "value" }), el("br"), el("span", { class: "limits muted" })),
    velocity: el("td", { class: "num velocity" }),
    current: el("td", { class: "num current" }),
    homing: el("td", { class: "homing" }),
    fault: el("td", { class: "fault" }),
  };
  const buttons = {};
  const actionsLine = el("div", { class: "axis-buttons" });
  for (const [action, label, tip] of AXIS_ACTIONS) {
    buttons[action] = el("button", { type: "button", dataset: { action, tip } }, label);
    actionsLine.append(buttons[action]);
  }
  const inputs = {
    jog: el("input", { type: "number", class: "jog-step", step, min: "0", value: step,
      "aria-label": `${a.name} jog step (${unit})` }),
    move: el("input", { type: "number", class: "move-target", step,
      placeholder: unit, "aria-label": `${a.name} move to (${unit})` }),
  };
  buttons["jog-minus"] = el("button", { type: "button", class: "jog",
    dataset: { action: "jog-minus", tip: "move back by the jog step" } }, "−");
  buttons["jog-plus"] = el("button", { type: "button", class: "jog",
    dataset: { action: "jog-plus", tip: "move forward by the jog step" } }, "+");
  buttons.move = el("button", { type: "button",
    dataset: { action: "move", tip: "move to this position at the profile speed" } }, "Go");
  const motionLine = el("div", { class: "axis-motion" },
    el("label", {}, "jog ", inputs.jog, ` ${unit}`), buttons["jog-minus"], buttons["jog-plus"],
    el("label", {}, "move to ", inputs.move, ` ${unit}`), buttons.move);
  cells.controls = el("td", { class: "controls" }, actionsLine, motionLine);
  const row = el("tr", { dataset: { axis: a.name } }, ...Object.values(cells));
  inputs.move.addEventListener("keydown", (ev) => {
    if (ev.key === "Enter" && !buttons.move.disabled) buttons.move.click();
  });
  return { row, cells, buttons, inputs, axis: a };
}

function updateAxisRow(r, a) {
  r.axis = a;
  const unit = a.unit || "";
  const faulted = a.state === "fault" || a.state === "fault_reaction_active" || !!a.fault;
  const silent = a.state === "silent";
  r.row.classList.toggle("faulted", faulted);
  r.row.classList.toggle("silent", silent);
  r.row.classList.toggle("controlled", a.controlled);
  r.row.dataset.state = a.state;
  text(r.cells.name.querySelector(".role"), a.role ? a.role.replace("_", " ") : "no role");
  r.cells.name.querySelector(".badge").hidden = !a.controlled;
  text(r.cells.state, a.state);
  r.cells.state.title = silent ? "the node stopped answering" : (a.enabled ? "powered" : "not powered");
  text(r.cells.mode, a.mode);
  const pos = r.cells.position;
  text(pos.querySelector(".value"), fmt(a.position, 3, ` ${unit}`));
  pos.dataset.value = a.position === null ? "" : String(a.position);
  const [lo, hi] = a.limits || [null, null];
  text(pos.querySelector(".limits"), `limits [${limitText(lo)}, ${limitText(hi)}]`);
  text(r.cells.velocity, fmt(a.velocity, 3, ` ${unit}/s`));
  text(r.cells.current, fmt(a.current_a, 3, " A"));
  text(r.cells.homing, a.homing);
  r.cells.homing.classList.toggle("bad", a.homing.startsWith("failed"));
  const code = a.fault_code === null || a.fault_code === undefined ? null : hex(a.fault_code);
  text(r.cells.fault, a.fault ? (code ? `${a.fault} (${code})` : a.fault) : (code ? code : "—"));

  const owner = a.controlled
    ? `the bend controller is commanding this drive (controller ${lastControllerState}): ` +
      "stop and disarm it to use the drive by hand"
    : "";
  r.cells.controls.title = owner;
  for (const [action, b] of Object.entries(r.buttons)) {
    const motion = action === "jog-minus" || action === "jog-plus" || action === "move";
    let why = owner;
    if (!why && motion && !a.enabled) why = "enable the axis first";
    const disabled = why !== "";
    if (b.disabled !== disabled) b.disabled = disabled;
    const title = disabled ? `disabled: ${why}` : b.dataset.tip;
    if (b.title !== title) b.title = title;
  }
  for (const input of Object.values(r.inputs)) {
    const disabled = a.controlled;
    if (input.disabled !== disabled) input.disabled = disabled;
  }
}

function renderAxes(axes) {
  const body = $("axes").querySelector("tbody");
  const names = axes.map((a) => a.name);
  const same = names.length === axisRows.size && names.every((n, i) => [...axisRows.keys()][i] === n);
  if (!same) {
    const keep = new Map();
    for (const a of axes) keep.set(a.name, axisRows.get(a.name) || buildAxisRow(a));
    axisRows.clear();
    for (const [n, r] of keep) axisRows.set(n, r);
    body.replaceChildren(...[...axisRows.values()].map((r) => r.row));
  }
  $("axes-none").hidden = axes.length > 0;
  for (const a of axes) updateAxisRow(axisRows.get(a.name), a);
}

function sayAxes(message) {
  const box = $("axes-message");
  box.textContent = message;
  box.classList.toggle("error", message !== "");
}

function numberOrNull(input) {
  const v = input.value.trim();
  return v === "" || !Number.isFinite(Number(v)) ? null : Number(v);
}

async function axisCommand(name, action) {
  const r = axisRows.get(name);
  const path = `/api/axes/${encodeURIComponent(name)}`;
  let call, what;
  if (action === "jog-minus" || action === "jog-plus") {
    const step = numberOrNull(r.inputs.jog);
    const distance = step === null ? null : (action === "jog-minus" ? -1 : 1) * Math.abs(step);
    call = () => api("POST", `${path}/jog`, { distance });
    what = `jog ${distance === null ? "" : distance}`;
  } else if (action === "move") {
    const position = numberOrNull(r.inputs.move);
    call = () => api("POST", `${path}/move`, { position });
    what = `move to ${position === null ? "" : position}`;
  } else {
    call = () => api("POST", `${path}/${action}`);
    what = action.replace("-", " ");
  }
  try {
    await call();
    sayAxes("");
  } catch (err) {
    const detail = err.detail !== undefined ? `${err.detail} (HTTP ${err.status})` : err.message;
    sayAxes(`${name} ${what} refused: ${detail}`);
  }
}

$("axes").addEventListener("click", (ev) => {
  const button = ev.target.closest("button[data-action]");
  const row = button && button.closest("tr[data-axis]");
  if (!row || button.disabled) return;
  axisCommand(row.dataset.axis, button.dataset.action);
});

function renderShapes(shapes) {
  $("shapes-panel").hidden = !shapes.length;
  const body = $("shapes").querySelector("tbody");
  const rows = shapes.map((s) =>
    `<tr data-shape="${s.name}"><td>${s.name} (${s.model})</td><td class="num solved">${s.solved}</td>` +
    `<td class="num skipped">${s.skipped}</td><td class="num">${fmt(s.solve_ms_p50, 2)}</td>` +
    `<td class="num">${s.kappa_c_per_mm ? s.kappa_c_per_mm.map((k) => (k * 1000).toFixed(2)).join(", ") : "—"}</td>` +
    `<td class="num">${fmt(s.tip_bend_deg, 2, "°")}</td></tr>`).join("");
  if (body.innerHTML !== rows) body.innerHTML = rows;
}

// ---- Feedback: which estimator closes the loop, and every bend estimate side by side.
function renderFeedback(c, angles) {
  const select = $("feedback");
  const options = c.feedback_options || [];
  if ([...select.options].map((o) => o.value).join() !== options.join()) {
    select.replaceChildren(...options.map((n) => el("option", { value: n }, n)));
    select.value = c.feedback;
  }
  if (document.activeElement !== select && select.dataset.shown !== c.feedback) {
    select.value = c.feedback;
    select.dataset.shown = c.feedback;
  }
  const idle = c.state === "idle";
  const button = $("feedback-apply");
  button.disabled = !idle;
  button.title = idle ? "switch the feedback" : `disabled: the feedback changes only while idle (now ${c.state})`;
  const body = $("angles").querySelector("tbody");
  const rows = angles.map((a) => {
    const fusion = a.fusion ? ` title="scale ${a.fusion.scale}, offset ${a.fusion.offset_deg}°, used ${a.fusion.used}"` : "";
    const mark = a.name === c.feedback ? " class=\"feedback-row\"" : "";
    return `<tr${mark} data-estimator="${a.name}"><td${fusion}>${a.name}</td><td>${a.kind.replace(/_/g, " ")}</td>` +
      `<td class="num">${fmt(a.angle_deg, 2, "°")}</td>` +
      `<td class="num">${a.age_s === null ? "—" : (a.age_s * 1000).toFixed(0)}</td>` +
      `<td>${a.quality || "—"}</td><td class="num">${a.rejected === null || a.rejected === undefined ? "—" : a.rejected}</td></tr>`;
  }).join("");
  if (body.innerHTML !== rows) body.innerHTML = rows;
}

// ---- Ultrasound: the newest annotated frame of the first ultrasound estimator, ~4 Hz.
let usEstimator = null;
let usLoading = false;

function renderUltrasound(angles) {
  const us = angles.find((a) => a.kind === "ultrasound_angle");
  $("ultrasound-panel").hidden = !us;
  usEstimator = us ? us.name : null;
  if (us) {
    text($("us-status"), `${us.name}: ${us.angle_deg === null ? "tip not found" : fmt(us.angle_deg, 2, "°")}` +
      ` · ${us.quality || "—"} · rejected ${us.rejected === null ? "—" : us.rejected}`);
  }
}

function refreshUltrasound() {
  if (!usEstimator || usLoading) return;
  usLoading = true;
  const img = $("us-overlay");
  const next = new Image();
  next.onload = () => { img.src = next.src; usLoading = false; };
  next.onerror = () => { usLoading = false; };  // no frame yet: try again next time
  next.src = `/api/estimators/${encodeURIComponent(usEstimator)}/overlay.jpg?t=${Date.now()}`;
}
setInterval(refreshUltrasound, 250);

$("feedback-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const estimator = $("feedback").value;
  const box = $("feedback-message");
  try {
    await api("PUT", "/api/controller/feedback", { estimator });
    box.textContent = `the loop now closes on ${estimator}`;
    box.classList.remove("error");
  } catch (err) {
    box.textContent = `feedback not changed: ${err.message}`;
    box.classList.add("error");
  }
  $("feedback").dataset.shown = "";
});

function renderController(msg) {
  const c = msg.controller;
  lastControllerState = c.state;
  renderFeedback(c, msg.angles || []);
  renderUltrasound(msg.angles || []);
  const state = $("state");
  text(state, c.state);
  state.dataset.state = c.state;
  text($("measured"), fmt(c.measured_deg, 2, "°"));
  text($("reference"), fmt(c.reference_deg, 2, "°"));
  text($("error"), fmt(c.error_deg, 2, "°"));
  const truth = msg.truth;
  $("true-wrap").hidden = !truth;
  if (truth) text($("true"), fmt(truth.bend_deg, 2, "°"));
  text($("u-c"), fmt(c.u_c_deg, 2, "°"));
  text($("u-d"), c.observer && c.observer.enabled ? fmt(c.u_d_deg, 2, "°") : "off");
  text($("tendons"), pair(c.tendon_cmd_mm, 3, " mm"));
  text($("tensions"), pair(c.tendon_force_n, 2, " N"));
  renderMode(c);
  renderGains(c.gains);
  renderObserver(c.observer);
  const fault = $("fault");
  fault.hidden = !c.fault;
  if (c.fault) text(fault, `${c.fault.code}: ${c.fault.message}`);
  const banner = $("banner");
  banner.hidden = c.state !== "estopped" && c.state !== "faulted";
  if (c.state === "estopped") text(banner, "E-STOP: drives disabled. Reset to continue.");
  else if (c.state === "faulted") text(banner, `FAULT: drives disabled (${c.fault ? c.fault.message : "see controller"}). Reset to continue.`);
  const t = msg.timing;
  text($("timing"), `${t.rate_hz.toFixed(1)} Hz of ${t.nominal_rate_hz.toFixed(0)} · jitter p50 ${t.jitter_ms.p50.toFixed(3)} ` +
    `p99 ${t.jitter_ms.p99.toFixed(3)} max ${t.jitter_ms.max.toFixed(3)} ms · overruns ${t.overruns}`);
  const tendons = c.tendon_cmd_mm || [null, null];
  // a replay's seek sends the clock back: the last PLOT_WINDOW_S start again from there
  if (history.length && msg.t < history[history.length - 1][0]) history.length = 0;
  history.push([msg.t, c.reference_deg, c.measured_deg, truth ? truth.bend_deg : null, c.error_deg,
    c.u_c_deg, c.observer && c.observer.enabled ? c.u_d_deg : null, tendons[0], tendons[1]]);
  while (history.length && history[0][0] < msg.t - PLOT_WINDOW_S) history.shift();
}

// ---- Live plots: the last PLOT_WINDOW_S of telemetry, drawn on canvases each animation frame.
// Each series is a history column on the left (deg) or right (mm) axis.
const ANGLE_SERIES = [
  { k: 1, label: "reference", colour: "#d62728", width: 2 },
  { k: 2, label: "measured", colour: "#1f77b4", width: 1 },
  { k: 3, label: "true (twin)", colour: "#2ca02c", width: 1 },
  { k: 4, label: "error", colour: "#9467bd", width: 1, dash: [4, 3] },
];
const ACTUATION_SERIES = [
  { k: 5, label: "u_c (deg)", colour: "#8c564b", width: 1.5 },
  { k: 6, label: "u_d (deg)", colour: "#ff7f0e", width: 1.5 },
  { k: 7, label: "tendon + (mm)", colour: "#17becf", width: 1, axis: "right" },
  { k: 8, label: "tendon − (mm)", colour: "#7f7f7f", width: 1, axis: "right" },
];

function legend(id, series) {
  $(id).replaceChildren(...series.map((s) => {
    const swatch = el("span", { class: "swatch" });
    swatch.style.borderColor = s.colour;
    if (s.dash) swatch.style.borderStyle = "dashed";
    return el("span", { class: "entry", dataset: { series: s.label } }, swatch, s.label);
  }));
}

function range(series, tStart) {
  let lo = Infinity, hi = -Infinity;
  for (const r of history) {
    if (r[0] < tStart) continue;
    for (const s of series) if (r[s.k] !== null && r[s.k] !== undefined) { lo = Math.min(lo, r[s.k]); hi = Math.max(hi, r[s.k]); }
  }
  if (lo === Infinity) return null;
  if (hi - lo < 1e-6) { lo -= 0.5; hi += 0.5; }
  const pad = 0.1 * (hi - lo);
  return [lo - pad, hi + pad];
}

function drawChart(canvas, series, unit, rightUnit) {
  const ctx = canvas.getContext("2d");
  const w = canvas.width, h = canvas.height;
  ctx.clearRect(0, 0, w, h);
  if (history.length < 2) return;
  const tEnd = history[history.length - 1][0];
  const x = (t) => w * (1 - (tEnd - t) / PLOT_WINDOW_S);
  const axes = {};
  for (const side of ["left", "right"]) {
    const on = series.filter((s) => (s.axis || "left") === side);
    const r = on.length ? range(on, tEnd - PLOT_WINDOW_S) : null;
    if (r) axes[side] = { lo: r[0], hi: r[1], y: (v) => h * (1 - (v - r[0]) / (r[1] - r[0])) };
  }
  if (axes.left && axes.left.lo < 0 && axes.left.hi > 0) {
    ctx.strokeStyle = "#d9dde3";
    ctx.setLineDash([]);
    ctx.beginPath(); ctx.moveTo(0, axes.left.y(0)); ctx.lineTo(w, axes.left.y(0)); ctx.stroke();
  }
  for (const s of series) {
    const axis = axes[s.axis || "left"];
    if (!axis) continue;
    ctx.strokeStyle = s.colour;
    ctx.lineWidth = s.width;
    ctx.setLineDash(s.dash || []);
    ctx.beginPath();
    let pen = false;
    for (const r of history) {
      const v = r[s.k];
      if (v === null || v === undefined) { pen = false; continue; }
      if (pen) ctx.lineTo(x(r[0]), axis.y(v)); else ctx.moveTo(x(r[0]), axis.y(v));
      pen = true;
    }
    ctx.stroke();
  }
  ctx.setLineDash([]);
  ctx.fillStyle = "#6b7280";
  if (axes.left) {
    ctx.textAlign = "left";
    ctx.fillText(`${axes.left.hi.toFixed(1)}${unit}`, 4, 12);
    ctx.fillText(`${axes.left.lo.toFixed(1)}${unit}`, 4, h - 4);
  }
  if (axes.right) {
    ctx.textAlign = "right";
    ctx.fillText(`${axes.right.hi.toFixed(2)}${rightUnit}`, w - 4, 12);
    ctx.fillText(`${axes.right.lo.toFixed(2)}${rightUnit}`, w - 4, h - 4);
  }
}

function drawPlot() {
  drawChart($("plot"), ANGLE_SERIES, "°", "");
  drawChart($("plot-actuation"), ACTUATION_SERIES, "°", " mm");
}

function connect() {
  socket = new WebSocket(window.needlebench.socketUrl("/ws/telemetry"));  // lock.js: with the token
  socket.onopen = () => { reconnectDelay = 250; text($("link"), "live"); };
  socket.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type !== "telemetry" || !msg.controller) return;
    renderController(msg);
    renderDevices(msg.devices || []);
    renderAxes(msg.axes || []);
    renderShapes(msg.shapes || []);
    renderRecording(msg.recording || null, msg.t);
    noteTopics(msg);
    renderReplay(msg.replay || null);
    window.needlebench.telemetry(msg);  // runs.js: the run panel
  };
  socket.onclose = () => {
    text($("link"), "reconnecting…");
    setTimeout(connect, reconnectDelay);
    reconnectDelay = Math.min(reconnectDelay * 2, 5000);
  };
}

async function init() {
  try {
    const health = await api("GET", "/api/health");
    text($("bench-name"), health.bench);
    if (health.viser_port) {
      $("viser").src = `${location.protocol}//${location.hostname}:${health.viser_port}/`;
    } else {
      $("viser").hidden = true;
      $("viser-missing").hidden = false;
    }
  } catch (err) {
    say(`cannot reach the bench: ${err.message}`, true);
  }
  legend("plot-legend", ANGLE_SERIES);
  legend("plot-actuation-legend", ACTUATION_SERIES);
  showFieldsFor($("waveform").value);
  connect();
  refreshExperiments();
  (function frame() { drawPlot(); requestAnimationFrame(frame); })();
}

// ---- Reference editor: each input shows for the waveforms it belongs to (data-waveforms).
function showFieldsFor(waveform) {
  for (const label of $("reference-form").querySelectorAll("[data-waveforms]")) {
    label.hidden = !label.dataset.waveforms.split(" ").includes(waveform);
  }
}
$("waveform").addEventListener("change", () => showFieldsFor($("waveform").value));

async function applyCsvReference() {
  const file = $("csv-file").files[0];
  if (!file) throw new Error("choose a CSV file of time_s, angle_deg rows first");
  const query = new URLSearchParams({ name: file.name });
  const cycles = numberOrNull($("cycles"));
  if (cycles !== null) query.set("cycles", String(cycles));
  const r = await api("POST", `/api/controller/reference/csv?${query}`, await file.text(), "text/csv");
  say(`following the table ${file.name} (${r.state})`);
}

$("reference-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const waveform = $("waveform").value;
  try {
    if (waveform === "csv") { await applyCsvReference(); return; }
    const body = {
      waveform,
      amplitude_deg: waveform === "constant" ? 0 : Number($("amplitude").value),
      period_s: Number($("period").value),
      offset_deg: Number($("offset").value),
    };
    const cycles = numberOrNull($("cycles"));
    if (cycles !== null && waveform !== "constant") body.cycles = cycles;
    if (waveform === "chirp") {
      body.chirp_start_hz = Number($("chirp-start").value);
      body.chirp_end_hz = Number($("chirp-end").value);
      body.chirp_method = $("chirp-method").value;
    }
    const r = await api("PUT", "/api/controller/reference", body);
    say(`following ${body.waveform} (${r.state})`);
  } catch (err) { say(err.message, true); }
});

// ---- Mode, gains and observer: the forms show what the controller uses, until the operator
// edits them (then they keep the edit until applied or reverted).
function pair(values, digits, unit) {
  if (!values) return "—";
  return `${fmt(values[0], digits)} / ${fmt(values[1], digits)}${unit}`;
}

function renderMode(c) {
  const structure = c.actuation === "current"
    ? "current commands (u → current → torque → stroke)"
    : "position cascade (bend → tendon displacement → drive position loops)";
  const loop = c.open_loop ? "open loop (excitation)" : `closed on ${c.feedback}`;
  text($("mode"), `${structure} · ${loop}`);
  $("mode").dataset.actuation = c.actuation || "";
}

const GAIN_INPUTS = {
  kp: "gain-kp", ki: "gain-ki", kd: "gain-kd",
  derivative_filter_hz: "gain-filter", output_limit_deg: "gain-limit",
};
// seed 000 section 2.4: (P, I, D) tuned in simulation and on the bench
const GAIN_PRESETS = { sim: [1.2, 5, 0.02], bench: [0.45, 0.0075, 0.5] };
let gainsEdited = false;
let gainsInUse = null;

function renderGains(gains) {
  if (!gains) return;
  gainsInUse = gains;
  if (gainsEdited) return;
  for (const [key, id] of Object.entries(GAIN_INPUTS)) {
    const shown = String(gains[key]);
    if ($(id).value !== shown) $(id).value = shown;
  }
}

$("gains-form").addEventListener("input", (ev) => {
  if (ev.target.id === "gains-preset") return;
  gainsEdited = true;
  $("gains-form").classList.add("edited");
});

$("gains-preset").addEventListener("change", () => {
  const preset = GAIN_PRESETS[$("gains-preset").value];
  if (!preset) return;
  [$("gain-kp").value, $("gain-ki").value, $("gain-kd").value] = preset.map(String);
  $("gains-preset").value = "";
  gainsEdited = true;
  $("gains-form").classList.add("edited");
});

function revertGains() {
  gainsEdited = false;
  $("gains-form").classList.remove("edited");
  renderGains(gainsInUse);
}
$("gains-revert").addEventListener("click", () => { revertGains(); sayIn("gains-message", ""); });

$("gains-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const body = {};
  for (const [key, id] of Object.entries(GAIN_INPUTS)) body[key] = numberOrNull($(id));
  for (const key of Object.keys(body)) if (body[key] === null) delete body[key];
  try {
    const r = await api("PUT", "/api/controller/gains", body);
    const g = r.gains;
    gainsInUse = g;
    revertGains();
    sayIn("gains-message", `in use: kp ${g.kp}, ki ${g.ki}, kd ${g.kd}, D filter ${g.derivative_filter_hz} Hz, ` +
      `limit ${g.output_limit_deg}°`);
  } catch (err) { sayIn("gains-message", `gains not changed: ${err.message}`, true); }
});

let observerEdited = false;
let observerInUse = null;

function plantText(p) {
  if (!p) return "no nominal plant (identify one with needlebench sysid): it cannot be switched on";
  const delay = p.delay_s ? `, delay ${(p.delay_s * 1000).toFixed(0)} ms` : "";
  const fit = p.fit_percent === null || p.fit_percent === undefined ? "" : `, fit ${p.fit_percent.toFixed(0)} %`;
  return `plant K ${p.gain.toFixed(3)}, fn ${p.natural_frequency_hz.toFixed(2)} Hz, ζ ${p.damping_ratio.toFixed(2)}${delay}${fit}`;
}

function renderObserver(o) {
  if (!o) return;
  observerInUse = o;
  text($("observer-status"), `${o.enabled ? "on" : "off"} · Q ${o.cutoff_hz} Hz · ${plantText(o.plant)}`);
  $("observer-status").dataset.enabled = String(o.enabled);
  if (observerEdited) return;
  if ($("observer-enabled").checked !== o.enabled) $("observer-enabled").checked = o.enabled;
  if ($("observer-cutoff").value !== String(o.cutoff_hz)) $("observer-cutoff").value = String(o.cutoff_hz);
}

$("observer-form").addEventListener("input", () => { observerEdited = true; });

$("observer-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const body = { enabled: $("observer-enabled").checked };
  const cutoff = numberOrNull($("observer-cutoff"));
  if (cutoff !== null) body.cutoff_hz = cutoff;
  try {
    await api("PUT", "/api/controller/observer", body);
    observerEdited = false;  // the next telemetry shows the change
    sayIn("observer-message", `observer ${body.enabled ? "on" : "off"}`);
  } catch (err) {
    observerEdited = false;
    renderObserver(observerInUse);  // back to what the controller does
    sayIn("observer-message", `observer not changed: ${err.message}`, true);
  }
});

$("stop").addEventListener("click", async () => {
  try { const r = await api("POST", "/api/controller/stop"); say(`stopped: holding (${r.state})`); }
  catch (err) { say(err.message, true); }
});

$("reset").addEventListener("click", async () => {
  try { const r = await api("POST", "/api/controller/reset"); say(`reset (${r.state})`); }
  catch (err) { say(err.message, true); }
});

$("estop").addEventListener("click", async () => {
  try { const r = await api("POST", "/api/estop"); say(`E-STOP (${r.state}): drives disabled`, true); }
  catch (err) { say(`E-STOP request failed: ${err.message}. Use the hardware stop.`, true); }
});

// ---- Tracking experiments: start one, follow its progress, show its report when written.
const REPORT_WAIT_MS = 30000;  // the core draws the PNG after the run ends
const FIGURES = [
  ["mean_error_deg", "mean |error|", "°"],
  ["max_error_deg", "max |error|", "°"],
  ["min_error_deg", "min |error|", "°"],
  ["rms_error_deg", "rms error", "°"],
  ["delay_s", "delay (10 % rule, mean)", " s"],
  ["delay_max_s", "delay (longest)", " s"],
  ["mean_error_ignoring_delay_deg", "mean |error| ignoring delay", "°"],
  ["max_error_ignoring_delay_deg", "max |error| ignoring delay", "°"],
  ["min_error_ignoring_delay_deg", "min |error| ignoring delay", "°"],
  ["steps", "steps", ""],
  ["unreached_steps", "steps never reached", ""],
  ["samples", "samples", ""],
];
// the paper's metric (the feedback), the tracker alone under a fused feedback, the twin's truth
const FIGURE_SOURCES = [
  ["", "feedback (paper's metric)"],
  ["tracker_", "tracker alone"],
  ["true_", "true angle (twin)"],
];
let expFollowing = null;

function sayExp(message, isError = false) { sayIn("exp-message", message, isError); }

function figureCell(value, unit) {
  if (value === null || value === undefined) return "—";
  if (Number.isInteger(value) && unit === "") return String(value);
  const digits = Math.abs(value) < 0.01 && value !== 0 ? 4 : (unit === " s" ? 2 : 3);
  return `${value.toFixed(digits)}${unit}`;
}

function renderFigures(summary) {
  const sources = FIGURE_SOURCES.filter(([prefix]) => `${prefix}mean_error_deg` in summary);
  const head = el("tr", {}, el("th", {}, "figure"),
    ...sources.map(([prefix, name]) => el("th", { class: "num", dataset: { source: prefix || "feedback" } }, name)));
  $("exp-figures").querySelector("thead").replaceChildren(head);
  const rows = FIGURES.filter(([key]) => sources.some(([prefix]) => `${prefix}${key}` in summary))
    .map(([key, name, unit]) => el("tr", { dataset: { figure: key } }, el("td", {}, name),
      ...sources.map(([prefix]) => el("td", { class: "num", dataset: { key: `${prefix}${key}` } },
        figureCell(summary[`${prefix}${key}`], unit)))));
  $("exp-figures").querySelector("tbody").replaceChildren(...rows);
}

function gainsText(g) {
  return g ? `kp ${g.kp}, ki ${g.ki}, kd ${g.kd}` : "—";
}

async function showReport(s) {
  const sum = s.summary;
  const report = $("exp-report");
  report.dataset.id = s.id;
  text($("exp-title"), `${s.id}: ${sum.waveform}, ${sum.amplitude_deg}° amplitude, ${sum.period_s} s period, ` +
    `${sum.cycles} cycles${sum.label ? ` · ${sum.label}` : ""}`);
  const noise = sum.feedback_noise_deg === null || sum.feedback_noise_deg === undefined
    ? "" : ` (noise σ ${sum.feedback_noise_deg}°)`;
  text($("exp-meta"), `feedback ${sum.feedback}${noise}, Table II row ${String(sum.tracking).toUpperCase()} · ` +
    `gains ${sum.gains_preset}: ${gainsText(sum.gains)} · observer ${sum.observer ? "on" : "off"} · ` +
    `${sum.actuation} actuation · ran ${fmt(sum.wall_s, 1, " s")}`);
  renderFigures(sum);
  $("exp-link-json").href = s.files.report;
  $("exp-link-md").href = s.files.table;
  $("exp-link-png").href = s.files.plot;
  $("exp-plot").src = s.files.plot;
  report.hidden = false;
  try {
    const res = await fetch(s.files.table);
    text($("exp-table-md"), res.ok ? await res.text() : `table.md: HTTP ${res.status}`);
  } catch (err) { text($("exp-table-md"), `table.md: ${err.message}`); }
}

function renderRun(s) {
  const running = s.state === "running";
  $("exp-run").hidden = false;
  $("exp-run").dataset.state = s.state;
  $("exp-progress").value = s.progress;
  const req = s.request;
  const total = req.cycles * req.period_s;
  let status = `${s.id}: ${s.state}`;
  if (running) status += ` · ${(s.progress * 100).toFixed(0)} % of ${total.toFixed(0)} s`;
  else if (s.state === "done" && !s.files) status += " · writing the report…";
  text($("exp-status"), status);
  $("exp-start").disabled = running;
  $("exp-abort").disabled = !running;
}

async function followExperiment(id) {
  expFollowing = id;
  let doneAt = null;
  let s = null;
  while (expFollowing === id) {
    try {
      s = await api("GET", `/api/experiments/${encodeURIComponent(id)}`);
    } catch (err) {
      sayExp(`lost track of ${id}: ${err.message}`, true);
      await sleep(1000);
      continue;
    }
    renderRun(s);
    if (s.state === "done" && !s.files) {
      doneAt = doneAt || Date.now();
      if (Date.now() - doneAt > REPORT_WAIT_MS) {
        sayExp(`${id} is done but its report was not written in ${REPORT_WAIT_MS / 1000} s`, true);
        break;
      }
    } else if (s.state !== "running" && s.state !== "evaluating") break;
    await sleep(s.state === "running" ? 500 : 250);
  }
  if (expFollowing !== id || s === null) return;
  expFollowing = null;
  $("exp-start").disabled = false;
  $("exp-abort").disabled = true;
  if (s.state === "done" && s.files) {
    sayExp(`${id} done: mean error ${figureCell(s.summary.mean_error_deg, "°")}`);
    await showReport(s);
  } else if (s.state !== "done") {
    sayExp(`${id} ${s.state}: ${s.error || "no reason given"}`, true);
  }
  refreshExperiments();
}

function experimentRow(s) {
  const r = s.request;
  const mean = s.summary ? figureCell(s.summary.mean_error_deg, "°") : "—";
  const button = el("button", { type: "button", dataset: { show: s.id } }, "Show");
  button.disabled = s.state !== "done";
  button.title = s.state === "done" ? "show this run's report" : `no report: the run ${s.state}`;
  return el("tr", { dataset: { experiment: s.id, state: s.state } },
    el("td", {}, s.request.label ? `${s.id} (${s.request.label})` : s.id),
    el("td", {}, `${r.waveform} ${r.amplitude_deg}° / ${r.period_s} s × ${r.cycles}`),
    el("td", { class: "state" }, s.state), el("td", { class: "num" }, mean), el("td", {}, button));
}

async function refreshExperiments() {
  let list;
  try { list = (await api("GET", "/api/experiments")).experiments; }
  catch (err) { sayExp(`cannot list the runs: ${err.message}`, true); return; }
  $("exp-list").querySelector("tbody").replaceChildren(...list.slice().reverse().map(experimentRow));
  $("exp-none").hidden = list.length > 0;
  const running = list.find((s) => s.state === "running");
  if (running && expFollowing !== running.id) followExperiment(running.id);
}

$("exp-list").addEventListener("click", async (ev) => {
  const button = ev.target.closest("button[data-show]");
  if (!button || button.disabled) return;
  try {
    const s = await api("GET", `/api/experiments/${encodeURIComponent(button.dataset.show)}`);
    if (!s.files) { sayExp(`${s.id} has no report yet`, true); return; }
    sayExp("");
    await showReport(s);
  } catch (err) { sayExp(err.message, true); }
});

$("experiment-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const body = {
    waveform: $("exp-waveform").value,
    amplitude_deg: Number($("exp-amplitude").value),
    period_s: Number($("exp-period").value),
    cycles: Number($("exp-cycles").value),
    offset_deg: Number($("exp-offset").value),
    gains: $("exp-gains").value,
    label: $("exp-label").value,
  };
  const observer = $("exp-observer").value;
  if (observer) body.observer = observer === "on";
  try {
    const s = await api("POST", "/api/experiments/track", body);
    sayExp(`started ${s.id}`);
    $("exp-report").hidden = true;
    renderRun(s);
    refreshExperiments();
    followExperiment(s.id);
  } catch (err) { sayExp(`not started: ${err.message}`, true); }
});

$("exp-abort").addEventListener("click", async () => {
  const id = expFollowing;
  if (!id) return;
  try { await api("POST", `/api/experiments/${encodeURIComponent(id)}/abort`); }
  catch (err) { sayExp(`abort refused: ${err.message}`, true); }
});


// ---- Recording: start with the operator's metadata, the live per-topic counters (written,
// sequence gaps, back-pressure) from telemetry while it runs, event marks, stop; the sessions on
// disk with their drops, a download link and delete (after a confirmation).
const REC_LIST_REFRESH_MS = 10000;
let recRunning = null;  // id of the session being recorded, as the telemetry says
let recStartT = null;  // its start on the bench clock (the time event marks are given in)

function sayRec(message, isError = false) { sayIn("rec-message", message, isError); }

function sessionIdOf(path) {
  return path.split("/").pop().replace(/\.mcap$/, "");
}

function bytesText(n) {
  if (n === null || n === undefined) return "—";
  if (n < 1024) return `${n} B`;
  if (n < 1024 * 1024) return `${(n / 1024).toFixed(1)} kB`;
  if (n < 1024 ** 3) return `${(n / 1024 ** 2).toFixed(1)} MB`;
  return `${(n / 1024 ** 3).toFixed(2)} GB`;
}

function durationText(s) {
  if (s === null || s === undefined) return "—";
  if (s < 120) return `${s.toFixed(1)} s`;
  const m = Math.floor(s / 60);
  return `${m}:${String(Math.floor(s - 60 * m)).padStart(2, "0")} min`;
}

function dropsOf(c) { return (c.sequence_gaps || 0) + (c.backpressure || 0) + (c.errors || 0); }

function renderRecording(rec, t) {
  const id = rec && !rec.stopped ? sessionIdOf(rec.path) : null;
  if (id !== recRunning) {
    recRunning = id;
    refreshRecordings();  // started or stopped, here or elsewhere
  }
  $("rec-live").hidden = !id;
  $("rec-start").disabled = !!id;
  $("recording-panel").classList.toggle("recording", !!id);
  if (!id) return;
  recStartT = t - rec.duration_s;
  const names = Object.keys(rec.topics).sort();
  let written = 0, gaps = 0, pressure = 0, errors = 0;
  for (const n of names) {
    const c = rec.topics[n];
    written += c.written; gaps += c.sequence_gaps; pressure += c.backpressure; errors += c.errors;
  }
  $("rec-status").dataset.drops = String(gaps + pressure + errors);
  text($("rec-status"), `● recording ${id} · ${durationText(rec.duration_s)} · ${written} messages · ` +
    `${gaps} sequence gaps, ${pressure} back-pressure, ${errors} errors · queue ${rec.queued}`);
  const rows = names.map((n) => {
    const c = rec.topics[n];
    const bad = (v) => (v > 0 ? " bad" : "");
    return `<tr data-topic="${n}"><td>${n}</td><td class="num written">${c.written}</td>` +
      `<td class="num gaps${bad(c.sequence_gaps)}">${c.sequence_gaps}</td>` +
      `<td class="num backpressure${bad(c.backpressure)}">${c.backpressure}</td>` +
      `<td class="num errors${bad(c.errors)}">${c.errors}</td></tr>`;
  }).join("");
  const body = $("rec-topics").querySelector("tbody");
  if (body.innerHTML !== rows) body.innerHTML = rows;
  // the running session's row in the list follows the live counters between list refreshes
  const listed = $("rec-list").querySelector(`tr[data-recording="${CSS.escape(id)}"][data-running="true"]`);
  if (listed) {
    text(listed.querySelector(".duration"), durationText(rec.duration_s));
    text(listed.querySelector(".topics"), `${names.length} (${written} msgs)`);
    text(listed.querySelector(".drops"), String(gaps + pressure + errors));
    listed.querySelector(".drops").classList.toggle("bad", gaps + pressure + errors > 0);
  }
}

function recordingRow(r) {
  const title = [r.operator ? `operator ${r.operator}` : "", r.notes || "", r.bench ? `bench ${r.bench}` : ""]
    .filter((s) => s).join(" · ");
  const name = el("td", { class: "name", title }, el("strong", {}, r.id));
  if (r.running) name.append(" ", el("span", { class: "badge live" }, "recording"));
  if (r.unfinished) name.append(el("br"), el("span", { class: "problem" }, r.problem || "unfinished"));
  const topics = Object.entries(r.topics).sort(([a], [b]) => a.localeCompare(b));
  const topicCell = el("td", { class: "num topics",
    title: topics.map(([t, c]) => `${t}: ${c.messages}`).join("\n") },
  r.unfinished ? "—" : `${topics.length} (${r.messages} msgs)`);
  const drops = r.drops ? dropsOf(r.drops) : null;
  const dropCell = el("td", { class: `num drops${drops ? " bad" : ""}`,
    title: r.drops ? `sequence gaps ${r.drops.sequence_gaps}, back-pressure ${r.drops.backpressure}, ` +
      `errors ${r.drops.errors}` : "not stored: the session never stopped" },
  drops === null ? "—" : String(drops));
  const actions = el("td", { class: "actions" });
  if (r.download) {
    actions.append(el("a", { href: r.download, download: r.file, class: "download",
      title: "the MCAP file (opens in Foxglove)" }, "download"));
  }
  if (!r.running) {
    actions.append(" ", el("button", { type: "button", class: "delete", dataset: { delete: r.id },
      title: "delete this session's file" }, "Delete"));
  }
  const started = r.start_time_epoch_s === null ? "—" : new Date(r.start_time_epoch_s * 1000).toLocaleString();
  return el("tr", { dataset: { recording: r.id, running: String(r.running), unfinished: String(r.unfinished) } },
    name, el("td", { class: "started" }, started),
    el("td", { class: "num duration" }, durationText(r.duration_s)),
    el("td", { class: "num size" }, bytesText(r.size_bytes)), topicCell, dropCell, actions);
}

let recListing = null;  // the latest list, for the confirmation dialog

async function refreshRecordings() {
  let list;
  try { list = await api("GET", "/api/recordings"); }
  catch (err) { sayRec(`cannot list the sessions: ${err.message}`, true); return; }
  recListing = list;
  $("rec-list").querySelector("tbody").replaceChildren(...list.recordings.map(recordingRow));
  $("rec-none").hidden = list.recordings.length > 0;
  updateAb(list.recordings);
}

$("rec-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const body = { operator: $("rec-operator").value, notes: $("rec-notes").value };
  const name = $("rec-name").value.trim();
  if (name) body.name = name;
  try {
    const r = await api("POST", "/api/recordings", body);
    sayRec(`recording ${r.id}`);
    $("rec-name").value = "";
    refreshRecordings();
  } catch (err) { sayRec(`not started: ${err.message}`, true); }
});

$("rec-stop").addEventListener("click", async () => {
  const id = recRunning;
  if (!id) return;
  $("rec-stop").disabled = true;
  try {
    const r = await api("POST", `/api/recordings/${encodeURIComponent(id)}/stop`,
      { notes: $("rec-stop-notes").value });
    const drops = r.drops ? dropsOf(r.drops) : 0;
    sayRec(`stopped ${r.id}: ${durationText(r.duration_s)}, ${r.messages} messages, ` +
      `${bytesText(r.size_bytes)}, ${drops} dropped`, drops > 0);
    $("rec-stop-notes").value = "";
    refreshRecordings();
  } catch (err) { sayRec(`stop refused: ${err.message}`, true); }
  finally { $("rec-stop").disabled = false; }
});

async function markEvent(label) {
  const id = recRunning;
  if (!id || !label.trim()) return;
  try {
    const r = await api("POST", `/api/recordings/${encodeURIComponent(id)}/events`, { label });
    const at = recStartT === null ? "" : ` ${(r.t - recStartT).toFixed(2)} s into ${id}`;
    sayRec(`marked “${r.label}”${at} (event ${r.seq})`);
  } catch (err) { sayRec(`event not marked: ${err.message}`, true); }
}

for (const b of document.querySelectorAll("#rec-live .rec-event")) {
  b.addEventListener("click", () => markEvent(b.dataset.label));
}
$("rec-event-mark").addEventListener("click", async () => {
  await markEvent($("rec-event-label").value);
  $("rec-event-label").value = "";
});
$("rec-event-label").addEventListener("keydown", (ev) => {
  if (ev.key === "Enter") { ev.preventDefault(); $("rec-event-mark").click(); }
});

$("rec-list").addEventListener("click", (ev) => {
  const button = ev.target.closest("button[data-delete]");
  if (!button) return;
  const id = button.dataset.delete;
  const r = recListing && recListing.recordings.find((x) => x.id === id);
  const dialog = $("rec-confirm");
  dialog.dataset.id = id;
  text($("rec-confirm-text"), `${id}${r ? ` (${durationText(r.duration_s)}, ${bytesText(r.size_bytes)})` : ""}: ` +
    "its MCAP file is removed from the bench for good.");
  dialog.returnValue = "";
  dialog.showModal();
});

$("rec-confirm").addEventListener("close", async () => {
  const dialog = $("rec-confirm");
  const id = dialog.dataset.id;
  if (dialog.returnValue !== "delete" || !id) return;
  try {
    await api("DELETE", `/api/recordings/${encodeURIComponent(id)}`);
    sayRec(`deleted ${id}`);
  } catch (err) { sayRec(`not deleted: ${err.message}`, true); }
  refreshRecordings();
});

// ---- Timeline plots (issue 8): a field over a whole session from the series endpoints, as a
// min/max band with the last value of each bin, and the samples themselves once a zoom window
// is short enough (the server decides: `full_rate`). The data are drawn once onto a cached
// canvas; the play head and a zoom drag are painted over it, so a telemetry frame costs a blit.
const PLOT_PAD = { left: 52, right: 10, top: 10, bottom: 20 };
const MIN_ZOOM_PX = 5;  // a shorter drag is a click, not a window
const MIN_WINDOW_S = 0.005;
const MAX_PLOT_BINS = 2000;  // about one bin per pixel; the server allows 5000

function errText(err) {
  return err.detail !== undefined ? `${err.detail} (HTTP ${err.status})` : err.message;
}

function niceStep(span, count) {
  const raw = span / Math.max(1, count);
  const p = 10 ** Math.floor(Math.log10(raw));
  for (const m of [1, 2, 5]) if (m * p >= raw) return m * p;
  return 10 * p;
}

function tickText(v, step) {
  const digits = Math.min(6, Math.max(0, -Math.floor(Math.log10(step) + 1e-9)));
  return (Math.abs(v) < step / 1e6 ? 0 : v).toFixed(digits);
}

class TimelinePlot {
  // onZoom(t0_s, t1_s): the operator dragged a window across the plot (times on its axis)
  constructor(canvas, onZoom) {
    this.canvas = canvas;
    this.onZoom = onZoom;
    this.layers = [];  // {label, colour, width, offset_s, data: a series answer}
    this.view = null;  // [t0_s, t1_s] shown
    this.events = [];  // {t_s, label}
    this.playhead = null;
    this.drag = null;  // {x0, x1}, CSS px
    this.base = document.createElement("canvas");
    this.baseValid = false;
    this.queued = false;
    canvas.addEventListener("pointerdown", (ev) => this.down(ev));
    canvas.addEventListener("pointermove", (ev) => this.move(ev));
    canvas.addEventListener("pointerup", (ev) => this.up(ev));
    canvas.addEventListener("pointercancel", () => { this.drag = null; this.request(); });
    new ResizeObserver(() => this.invalidate()).observe(canvas);
  }

  // bins to ask for: about one per pixel of the plot area
  bins() {
    const w = this.canvas.clientWidth - PLOT_PAD.left - PLOT_PAD.right;
    return Math.max(50, Math.min(MAX_PLOT_BINS, Math.round(w)));
  }

  setData(layers, view) {
    this.layers = layers;
    this.view = view;
    const full = layers.length > 0 && layers.every((l) => l.data.full_rate);
    this.canvas.dataset.fullRate = String(full);
    this.canvas.dataset.series = String(layers.filter((l) => l.data.t_s.length > 0).length);
    this.canvas.dataset.window = `${view[0].toFixed(3)},${view[1].toFixed(3)}`;
    this.canvas.dataset.fetches = String(Number(this.canvas.dataset.fetches || 0) + 1);
    this.invalidate();
  }

  setEvents(events) { this.events = events; this.invalidate(); }

  setPlayhead(t_s) {
    if (t_s === this.playhead) return;
    this.playhead = t_s;
    this.request();
  }

  invalidate() { this.baseValid = false; this.request(); }

  request() {
    if (this.queued) return;
    this.queued = true;
    requestAnimationFrame(() => { this.queued = false; this.paint(); });
  }

  area(w, h) {
    return { left: PLOT_PAD.left, right: w - PLOT_PAD.right, top: PLOT_PAD.top, bottom: h - PLOT_PAD.bottom };
  }

  xOf(t_s, a) {
    const [t0, t1] = this.view;
    return a.left + ((t_s - t0) / (t1 - t0)) * (a.right - a.left);
  }

  tOf(px, a) {
    const [t0, t1] = this.view;
    return t0 + ((px - a.left) / (a.right - a.left)) * (t1 - t0);
  }

  // the value range of what is in view, padded
  yRange() {
    const [t0, t1] = this.view;
    let lo = Infinity, hi = -Infinity;
    for (const l of this.layers) {
      const d = l.data;
      const reach = d.full_rate ? 0 : d.bin_width_s;
      for (let i = 0; i < d.t_s.length; i++) {
        const t = d.t_s[i] + l.offset_s;
        if (t + reach < t0 || t > t1) continue;
        lo = Math.min(lo, d.min[i]);
        hi = Math.max(hi, d.max[i]);
      }
    }
    if (lo === Infinity) return [-1, 1];
    if (hi - lo < 1e-9) { lo -= 0.5; hi += 0.5; }
    const pad = 0.06 * (hi - lo);
    return [lo - pad, hi + pad];
  }

  renderBase(w, h, dpr) {
    const c = this.base;
    c.width = Math.round(w * dpr);
    c.height = Math.round(h * dpr);
    const ctx = c.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, w, h);
    ctx.font = "11px system-ui, sans-serif";
    const a = this.area(w, h);
    if (!this.view) {
      this.canvas.dataset.points = "0";
      return;
    }
    const [lo, hi] = this.yRange();
    const y = (v) => a.bottom - ((v - lo) / (hi - lo)) * (a.bottom - a.top);
    this.drawGrid(ctx, a, y, lo, hi);
    ctx.save();
    ctx.beginPath();
    ctx.rect(a.left, a.top, a.right - a.left, a.bottom - a.top);
    ctx.clip();
    let points = 0;
    for (const l of this.layers) points += this.drawLayer(ctx, l, a, y);
    this.drawEvents(ctx, a);
    ctx.restore();
    ctx.strokeStyle = "#d9dde3";
    ctx.lineWidth = 1;
    ctx.strokeRect(a.left + 0.5, a.top + 0.5, a.right - a.left - 1, a.bottom - a.top - 1);
    this.canvas.dataset.points = String(points);
  }

  drawGrid(ctx, a, y, lo, hi) {
    const [t0, t1] = this.view;
    ctx.lineWidth = 1;
    ctx.fillStyle = "#6b7280";
    const tStep = niceStep(t1 - t0, (a.right - a.left) / 90);
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    for (let k = Math.ceil(t0 / tStep); k * tStep <= t1 + 1e-9; k++) {
      const px = Math.round(this.xOf(k * tStep, a)) + 0.5;
      ctx.strokeStyle = "#eceef1";
      ctx.beginPath(); ctx.moveTo(px, a.top); ctx.lineTo(px, a.bottom); ctx.stroke();
      const label = tickText(k * tStep, tStep);
      const half = ctx.measureText(label).width / 2;  // kept inside the canvas at the edges
      ctx.fillText(label, Math.min(px, a.right + PLOT_PAD.right - half - 1), a.bottom + 4);
    }
    ctx.textAlign = "left";
    ctx.fillText("t (s)", 4, a.bottom + 4);  // the unit in the corner, clear of the ticks
    ctx.textAlign = "right";
    const vStep = niceStep(hi - lo, (a.bottom - a.top) / 36);
    ctx.textBaseline = "middle";
    for (let k = Math.ceil(lo / vStep); k * vStep <= hi; k++) {
      const py = Math.round(y(k * vStep)) + 0.5;
      ctx.strokeStyle = k === 0 ? "#c3c8d0" : "#eceef1";
      ctx.beginPath(); ctx.moveTo(a.left, py); ctx.lineTo(a.right, py); ctx.stroke();
      ctx.fillText(tickText(k * vStep, vStep), a.left - 4, py);
    }
  }

  // a layer's band (binned) and line; the number of points drawn
  drawLayer(ctx, l, a, y) {
    const d = l.data, n = d.t_s.length;
    if (n === 0) return 0;
    const [t0, t1] = this.view;
    const mid = d.full_rate ? 0 : d.bin_width_s / 2;  // a bin is drawn at its middle
    const t = (i) => d.t_s[i] + l.offset_s + mid;
    let i0 = 0, i1 = n - 1;  // what is in view, and one point beyond each edge
    while (i0 < n - 1 && t(i0 + 1) < t0) i0++;
    while (i1 > i0 && t(i1 - 1) > t1) i1--;
    if (!d.full_rate) {
      ctx.globalAlpha = 0.22;
      ctx.fillStyle = l.colour;
      ctx.beginPath();
      ctx.moveTo(this.xOf(t(i0), a), y(d.max[i0]));
      for (let i = i0 + 1; i <= i1; i++) ctx.lineTo(this.xOf(t(i), a), y(d.max[i]));
      for (let i = i1; i >= i0; i--) ctx.lineTo(this.xOf(t(i), a), y(d.min[i]));
      ctx.closePath();
      ctx.fill();
      ctx.globalAlpha = 1;
    }
    ctx.strokeStyle = l.colour;
    ctx.lineWidth = l.width || 1.5;
    ctx.setLineDash(l.dash || []);
    ctx.beginPath();
    ctx.moveTo(this.xOf(t(i0), a), y(d.last[i0]));
    for (let i = i0 + 1; i <= i1; i++) ctx.lineTo(this.xOf(t(i), a), y(d.last[i]));
    ctx.stroke();
    ctx.setLineDash([]);
    return i1 - i0 + 1;
  }

  drawEvents(ctx, a) {
    ctx.strokeStyle = "#b45309";
    ctx.fillStyle = "#b45309";
    ctx.lineWidth = 1;
    ctx.textAlign = "left";
    ctx.textBaseline = "top";
    for (const e of this.events) {
      const px = Math.round(this.xOf(e.t_s, a)) + 0.5;
      if (px < a.left || px > a.right) continue;
      ctx.setLineDash([3, 3]);
      ctx.beginPath(); ctx.moveTo(px, a.top); ctx.lineTo(px, a.bottom); ctx.stroke();
      ctx.setLineDash([]);
      ctx.fillText(e.label, px + 3, a.top + 2);
    }
  }

  paint() {
    const canvas = this.canvas;
    const w = Math.round(canvas.clientWidth), h = Math.round(canvas.clientHeight);
    if (w === 0 || h === 0) return;  // hidden: painted when shown (the resize observer)
    const dpr = window.devicePixelRatio || 1;
    if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
      canvas.width = Math.round(w * dpr);
      canvas.height = Math.round(h * dpr);
      this.baseValid = false;
    }
    if (!this.baseValid) { this.renderBase(w, h, dpr); this.baseValid = true; }
    const ctx = canvas.getContext("2d");
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    ctx.drawImage(this.base, 0, 0);
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    const a = this.area(w, h);
    if (this.view && this.playhead !== null) {
      const px = this.xOf(this.playhead, a);
      if (px >= a.left && px <= a.right) {
        ctx.strokeStyle = "#b91c1c";
        ctx.lineWidth = 2;
        ctx.beginPath(); ctx.moveTo(px, a.top); ctx.lineTo(px, a.bottom); ctx.stroke();
      }
    }
    canvas.dataset.playhead = this.playhead === null ? "" : this.playhead.toFixed(3);
    if (this.drag) {
      const x0 = Math.min(this.drag.x0, this.drag.x1), x1 = Math.max(this.drag.x0, this.drag.x1);
      ctx.fillStyle = "rgba(31, 111, 235, 0.15)";
      ctx.fillRect(x0, a.top, x1 - x0, a.bottom - a.top);
      ctx.strokeStyle = "#1f6feb";
      ctx.lineWidth = 1;
      ctx.strokeRect(x0 + 0.5, a.top + 0.5, x1 - x0, a.bottom - a.top - 1);
    }
  }

  pointerX(ev) {
    const r = this.canvas.getBoundingClientRect();
    const a = this.area(r.width, r.height);
    return { px: ev.clientX - r.left, a };
  }

  down(ev) {
    if (ev.button !== 0 || !this.view) return;
    const { px, a } = this.pointerX(ev);
    if (px < a.left || px > a.right) return;
    this.drag = { x0: px, x1: px };
    this.canvas.setPointerCapture(ev.pointerId);
    ev.preventDefault();
  }

  move(ev) {
    if (!this.drag) return;
    const { px, a } = this.pointerX(ev);
    this.drag.x1 = Math.min(Math.max(px, a.left), a.right);
    this.request();
  }

  up(ev) {
    if (!this.drag) return;
    const { a } = this.pointerX(ev);
    const x0 = Math.min(this.drag.x0, this.drag.x1), x1 = Math.max(this.drag.x0, this.drag.x1);
    this.drag = null;
    this.request();
    if (x1 - x0 < MIN_ZOOM_PX) return;
    let t0 = this.tOf(x0, a), t1 = this.tOf(x1, a);
    if (t1 - t0 < MIN_WINDOW_S) {
      const mid = (t0 + t1) / 2;
      [t0, t1] = [mid - MIN_WINDOW_S / 2, mid + MIN_WINDOW_S / 2];
    }
    this.onZoom(t0, t1);
  }
}

function binText(s) {
  if (s >= 1) return `${s.toFixed(2)} s`;
  return `${(s * 1000).toFixed(s >= 0.01 ? 0 : 1)} ms`;
}

function describeSeries(answers, view) {
  const full = answers.every((d) => d.full_rate);
  const samples = answers.reduce((n, d) => n + d.samples, 0);
  const widest = Math.max(...answers.map((d) => d.bin_width_s));
  const how = full ? "full rate" : `min/max per ${binText(widest)} bin`;
  return `${how} · ${samples} samples · ${view[0].toFixed(3)}–${view[1].toFixed(3)} s`;
}

// What a timeline can show: a topic and a (dotted) field, or a few of one topic together.
// The estimators and drives come from the telemetry (their topics are estimates/<name> and
// devices/<name>); any other field is typed in ("other…").
const CONTROLLER_FIELDS = [
  ["reference_deg", "reference (deg)", "#d62728"],
  ["measured_deg", "measured (deg)", "#1f77b4"],
  ["command_deg", "command (deg)", "#ff7f0e"],
  ["error_deg", "error (deg)", "#9467bd"],
  ["u_c_deg", "u_c, PID (deg)", "#8c564b"],
  ["u_d_deg", "u_d, observer (deg)", "#e377c2"],
  ["tendon_cmd_mm.0", "tendon + command (mm)", "#17becf"],
  ["tendon_cmd_mm.1", "tendon − command (mm)", "#7f7f7f"],
];
const PALETTE = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b"];
const CUSTOM = "custom";
const telemetryNames = { estimators: [], shapes: [], axes: [], key: "" };

function noteTopics(msg) {
  const estimators = (msg.angles || []).map((a) => a.name);
  const shapes = (msg.shapes || []).map((s) => s.name);
  const axes = (msg.axes || []).map((a) => a.name);
  const key = [estimators, shapes, axes].map((l) => l.join(",")).join("|");
  if (key === telemetryNames.key) return;
  Object.assign(telemetryNames, { estimators, shapes, axes, key });
  fillTimelineChoices();
  fillAbSeriesChoices();
}

function one(topic, field, label, colour) {
  return { value: `${topic}|${field}`, label: `${topic}: ${label}`, series: [{ topic, field, label, colour }] };
}

// estimates: the names given (their angle); devices: the drives among the topics given
function fieldChoices(estimators, axes, combined) {
  const choices = [];
  if (combined) {
    const rmc = CONTROLLER_FIELDS.slice(0, 3);
    choices.push({
      value: "controller|reference_deg,measured_deg,command_deg",
      label: "controller: reference, measured, command",
      series: rmc.map(([field, label, colour], i) =>
        ({ topic: "controller", field, label, colour, width: i === 0 ? 2 : 1.5 })),
    });
  }
  for (const [field, label, colour] of CONTROLLER_FIELDS) choices.push(one("controller", field, label, colour));
  estimators.forEach((n, i) => choices.push(one(`estimates/${n}`, "angle_deg", "angle (deg)", PALETTE[i % PALETTE.length])));
  for (const n of axes) {
    choices.push(one(`devices/${n}`, "position", "position", "#2ca02c"));
    choices.push(one(`devices/${n}`, "current_a", "current (A)", "#8c564b"));
  }
  choices.push({ value: CUSTOM, label: "other…", series: [] });
  return choices;
}

function fillChoices(select, choices, fallback) {
  const values = choices.map((c) => c.value);
  const keep = values.includes(select.value) ? select.value : fallback;
  if ([...select.options].map((o) => o.value).join("\n") !== values.join("\n")) {
    select.replaceChildren(...choices.map((c) => el("option", { value: c.value }, c.label)));
  }
  select.value = keep;
  select.choices = choices;
}

// the series a select stands for; for "other…", the typed topic and field (null: not given)
function chosenSeries(select, topicInput, fieldInput) {
  if (select.value !== CUSTOM) {
    const c = (select.choices || []).find((x) => x.value === select.value);
    return c ? c.series : null;
  }
  const topic = topicInput.value.trim(), field = fieldInput.value.trim();
  if (!topic || !field) return null;
  return [{ topic, field, label: `${topic}: ${field}`, colour: PALETTE[0] }];
}

// ---- Replay (issue 8), shown only on a served replay. Whether the server replays is read from
// the telemetry (its snapshots carry `replay`), so a live bench is never asked and its console
// shows no 404. The play head follows the telemetry (~30 Hz); commands go to /api/replay/*.
const SEEK_HOLD_MS = 3000;  // the scrubber shows a requested position until the replay is there
const CONTROL_HOLD_MS = 600;  // a control just changed ignores the telemetry this long
const SEEK_LANDED_S = 0.01;
const replay = {
  shown: false,
  status: null,  // the latest telemetry's replay status (no events)
  events: [],
  dragging: false,
  seek: null,  // {t_s, what, at}
  held: { rate: 0, loop: 0 },
};
const tl = { plot: new TimelinePlot($("tl-plot"), (t0, t1) => zoomTimeline(t0, t1)), view: null, token: 0 };

function sayReplay(message, isError = false) { sayIn("replay-message", message, isError); }

function rateText(rate) { return rate === "max" ? "as fast as possible" : `${rate}×`; }

function rateValue(rate) { return rate === "max" ? "max" : String(rate); }

function renderReplay(r) {
  const panel = $("replay-panel");
  if (!r) {
    if (panel.dataset.mode !== "live") {
      panel.dataset.mode = "live";
      panel.hidden = true;
      replay.shown = false;
    }
    return;
  }
  replay.status = r;
  if (!replay.shown) {
    replay.shown = true;
    panel.hidden = false;
    panel.dataset.mode = "replay";
    text($("replay-file"), r.file);
    const scrub = $("replay-scrub");
    scrub.max = String(r.duration_s);
    loadReplayEvents();
    loadTimeline();
  }
  renderReplayControls(r);
}

async function loadReplayEvents() {
  try {
    const s = await api("GET", "/api/replay");
    replay.events = s.events;
    renderReplayEvents(s.duration_s);
  } catch (err) {
    sayReplay(`cannot read the session's events: ${errText(err)}`, true);
  }
}

function renderReplayEvents(duration_s) {
  const events = replay.events;
  const marks = events.map((e, i) => {
    const pct = duration_s > 0 ? (100 * e.t_s) / duration_s : 0;
    const title = `${e.label} at ${e.t_s.toFixed(3)} s${e.note ? `: ${e.note}` : ""} (click to go there)`;
    return el("button", { type: "button", class: "mark", title, "aria-label": title,
      style: `left: ${Math.min(100, Math.max(0, pct)).toFixed(3)}%`, dataset: { index: String(i), label: e.label } });
  });
  $("replay-marks").replaceChildren(...marks);
  $("replay-events").replaceChildren(...events.map((e, i) => el("li", { dataset: { index: String(i) } },
    el("button", { type: "button", dataset: { index: String(i), label: e.label }, title: "go to this event" }, e.label),
    el("span", { class: "at" }, `${e.t_s.toFixed(3)} s`), el("span", { class: "muted" }, e.note || ""))));
  $("replay-events-none").hidden = events.length > 0;
  text($("replay-events-count"), `(${events.length})`);
  tl.plot.setEvents(events);
}

function renderReplayControls(r) {
  const now = performance.now();
  let shown = r.position_s;
  if (replay.seek) {
    const landed = Math.abs(r.position_s - replay.seek.t_s) < SEEK_LANDED_S;
    if (landed) sayReplay(`at ${replay.seek.what}`);
    if (landed || now - replay.seek.at > SEEK_HOLD_MS) replay.seek = null;
    else shown = replay.seek.t_s;
  }
  const scrub = $("replay-scrub");
  if (!replay.dragging) {
    text($("replay-clock"), `${r.position_s.toFixed(3)} s / ${r.duration_s.toFixed(3)} s`);
    if (Number(scrub.value) !== shown) scrub.value = String(shown);
  }
  scrub.dataset.position = r.position_s.toFixed(3);
  const play = $("replay-play");
  text(play, r.playing ? "Pause" : "Play");
  play.dataset.playing = String(r.playing);
  play.title = r.playing ? "hold the session here" : (r.at_end ? "play again from the start" : "play on from here");
  const rate = $("replay-rate");
  if (now > replay.held.rate && document.activeElement !== rate) {
    const v = rateValue(r.rate);
    if (![...rate.options].some((o) => o.value === v)) rate.append(el("option", { value: v }, `${v}×`));
    if (rate.value !== v) rate.value = v;
  }
  const loop = $("replay-loop");
  if (now > replay.held.loop && loop.checked !== r.loop) loop.checked = r.loop;
  const state = r.playing ? "playing" : (r.at_end ? "at the end" : "paused");
  const achieved = r.playing ? `, keeping ${r.achieved_rate.toFixed(2)}×` : "";
  let status = `${state} · rate ${rateText(r.rate)}${achieved} · loop ${r.loop ? "on" : "off"} · ` +
    `${r.ticks} ticks since the start or the last seek`;
  if (r.refused_commands.length) status += ` · refused on this bench: ${r.refused_commands.join("; ")}`;
  text($("replay-status"), status);
  $("replay-status").classList.toggle("refused", r.refused_commands.length > 0);
  for (const li of $("replay-events").children) {
    const e = replay.events[Number(li.dataset.index)];
    li.classList.toggle("passed", !!e && e.t_s <= r.position_s + 1e-6);
  }
  tl.plot.setPlayhead(shown);
}

async function replaySeek(body, t_s, what) {
  // said first: the telemetry may show the replay there before this answer comes back
  replay.seek = { t_s, what, at: performance.now() };
  sayReplay(`going to ${what}…`);
  try {
    await api("POST", "/api/replay/seek", body);
  } catch (err) {
    replay.seek = null;
    sayReplay(`seek to ${what} refused: ${errText(err)}`, true);
  }
}

function seekEvent(index) {
  const e = replay.events[index];
  if (e) replaySeek({ event: index }, e.t_s, `“${e.label}” (${e.t_s.toFixed(3)} s)`);
}

// POST a command whose answer is the replay's status; `then` words the outcome
async function replayCommand(path, body, refused, then) {
  try {
    const s = await api("POST", `/api/replay/${path}`, body);
    sayReplay(then(s));
    return s;
  } catch (err) {
    sayReplay(`${refused}: ${errText(err)}`, true);
    return null;
  }
}

$("replay-play").addEventListener("click", () => {
  const playing = replay.status && replay.status.playing;
  if (playing) replayCommand("pause", undefined, "pause refused", (s) => `paused at ${s.position_s.toFixed(3)} s`);
  else replayCommand("play", undefined, "play refused", (s) => `playing at ${rateText(s.rate)}`);
});

$("replay-rate").addEventListener("change", async () => {
  const v = $("replay-rate").value;
  replay.held.rate = Infinity;
  await replayCommand("rate", { rate: v === "max" ? "max" : Number(v) }, "rate not changed",
    (s) => `rate ${rateText(s.rate)}`);
  replay.held.rate = performance.now() + CONTROL_HOLD_MS;
});

$("replay-loop").addEventListener("change", async () => {
  const loop = $("replay-loop").checked;
  replay.held.loop = Infinity;
  await replayCommand("loop", { loop }, "loop not changed", (s) => `loop ${s.loop ? "on" : "off"}`);
  replay.held.loop = performance.now() + CONTROL_HOLD_MS;
});

$("replay-seek-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const t = numberOrNull($("replay-time"));
  if (t === null) { sayReplay("type a time in seconds from the session's start", true); return; }
  replaySeek({ t_s: t }, t, `${t.toFixed(3)} s`);
});

// the scrubber seeks when let go (its change event), not at every pixel of a drag
const scrub = $("replay-scrub");
scrub.addEventListener("pointerdown", () => { replay.dragging = true; });
scrub.addEventListener("input", () => {
  replay.dragging = true;
  text($("replay-clock"), `→ ${Number(scrub.value).toFixed(3)} s`);
});
scrub.addEventListener("change", () => {
  replay.dragging = false;
  const t = Number(scrub.value);
  replaySeek({ t_s: t }, t, `${t.toFixed(3)} s`);
});
for (const type of ["pointerup", "pointercancel"]) {
  window.addEventListener(type, () => { replay.dragging = false; });
}

for (const id of ["replay-events", "replay-marks"]) {
  $(id).addEventListener("click", (ev) => {
    const b = ev.target.closest("button[data-index]");
    if (b) seekEvent(Number(b.dataset.index));
  });
}

function fillTimelineChoices() {
  const choices = fieldChoices(telemetryNames.estimators, telemetryNames.axes, true);
  fillChoices($("tl-series"), choices, choices[0].value);
}

async function loadTimeline() {
  if (!replay.shown) return;
  const select = $("tl-series");
  $("tl-custom").hidden = select.value !== CUSTOM;
  const series = chosenSeries(select, $("tl-topic"), $("tl-field"));
  if (!series) {
    sayIn("tl-message", select.value === CUSTOM ? "give a topic and a field, then Plot" : "", select.value === CUSTOM);
    return;
  }
  const token = ++tl.token;
  const view = tl.view;
  const url = (s) => {
    const q = new URLSearchParams({ topic: s.topic, field: s.field, bins: String(tl.plot.bins()) });
    if (view) { q.set("start_s", view[0].toFixed(6)); q.set("end_s", view[1].toFixed(6)); }
    return `/api/replay/series?${q}`;
  };
  text($("tl-info"), "loading…");
  const got = await Promise.allSettled(series.map((s) => api("GET", url(s))));
  if (token !== tl.token) return;  // a newer zoom or choice
  const failed = got.map((g, i) => [g, series[i]]).filter(([g]) => g.status === "rejected");
  sayIn("tl-message", failed.map(([g, s]) => `${s.topic} ${s.field}: ${errText(g.reason)}`).join(" · "),
    failed.length > 0);
  const layers = got.map((g, i) => (g.status === "fulfilled" ? { ...series[i], offset_s: 0, data: g.value } : null))
    .filter((l) => l !== null);
  if (!layers.length) { text($("tl-info"), ""); return; }
  const shown = view || [Math.min(...layers.map((l) => l.data.start_s)), Math.max(...layers.map((l) => l.data.end_s))];
  tl.plot.setData(layers, shown);
  legend("tl-legend", layers);
  text($("tl-info"), describeSeries(layers.map((l) => l.data), shown));
}

function zoomTimeline(t0, t1) {
  const end = replay.status ? replay.status.duration_s : t1;
  tl.view = [Math.max(0, t0), Math.min(end, t1)];
  if (tl.view[1] - tl.view[0] < MIN_WINDOW_S) tl.view = [Math.max(0, tl.view[1] - MIN_WINDOW_S), tl.view[1]];
  loadTimeline();
}

$("tl-series").addEventListener("change", () => {
  $("tl-custom").hidden = $("tl-series").value !== CUSTOM;
  if ($("tl-series").value !== CUSTOM) loadTimeline();
  else sayIn("tl-message", "give a topic and a field, then Plot");
});
$("tl-plot-custom").addEventListener("click", () => loadTimeline());
$("tl-whole").addEventListener("click", () => { tl.view = null; loadTimeline(); });

// ---- A/B (issue 8): the same field of two finished sessions on one plot, lined up on their
// starts (start_epoch_s). By default a re-run and the session it re-ran (its metadata's
// rerun_of), drawn as soon as the list shows both; otherwise the operator picks and compares.
const AB_COLOURS = ["#1f77b4", "#d62728"];
const ab = {
  plot: new TimelinePlot($("ab-plot"), (t0, t1) => { ab.view = [t0, t1]; compareAb(); }),
  rows: new Map(),  // finished sessions by id
  epochs: new Map(),  // id -> start_epoch_s, from the last series fetched
  view: null,
  token: 0,
  touched: false,  // the operator chose the sessions: no more defaults
  defaulted: false,
};

function sayAb(message, isError = false) { sayIn("ab-message", message, isError); }

function fillSessionSelect(select, rows, fallback) {
  const ids = rows.map((r) => r.id);
  const keep = ids.includes(select.value) ? select.value : fallback;
  const options = rows.map((r) => el("option", { value: r.id }, `${r.id} (${durationText(r.duration_s)})`));
  if ([...select.options].map((o) => o.textContent).join("\n") !== options.map((o) => o.textContent).join("\n")) {
    select.replaceChildren(...options);
  }
  select.value = keep || "";
}

function fillAbSeriesChoices() {
  const topics = new Set();
  for (const id of [$("ab-a").value, $("ab-b").value]) {
    const r = ab.rows.get(id);
    if (r) for (const t of Object.keys(r.topics)) topics.add(t);
  }
  const shapes = new Set(telemetryNames.shapes);
  const estimators = [...topics].filter((t) => t.startsWith("estimates/")).map((t) => t.slice(10))
    .filter((n) => !shapes.has(n)).sort();
  const axes = telemetryNames.axes.filter((n) => topics.has(`devices/${n}`));
  fillChoices($("ab-series"), fieldChoices(estimators, axes, false), "controller|command_deg");
}

function updateAb(rows) {
  const finished = rows.filter((r) => !r.running && !r.unfinished);
  ab.rows = new Map(finished.map((r) => [r.id, r]));
  // newest first: B the newest, A the one before it, until a re-run pair says otherwise
  fillSessionSelect($("ab-a"), finished, finished.length > 1 ? finished[1].id : (finished[0] || {}).id);
  fillSessionSelect($("ab-b"), finished, (finished[0] || {}).id);
  fillAbSeriesChoices();
  const enough = finished.length >= 2;
  $("ab-compare").disabled = !enough;
  $("ab-compare").title = enough ? "fetch both sessions and overlay them" : "disabled: needs two finished sessions";
  if (!enough) text($("ab-info"), "needs two finished sessions");
  else if ($("ab-info").textContent === "needs two finished sessions") text($("ab-info"), "");
  if (!ab.touched && !ab.defaulted && enough) defaultAbPair(finished);
}

// the session `r` re-ran (the list carries it)
function rerunOf(r) {
  return r.rerun_of || null;
}

function defaultAbPair(finished) {
  for (const r of finished) {
    const of = rerunOf(r);
    const original = of === null ? null : sessionIdOf(of);
    if (original === null || !ab.rows.has(original)) continue;
    $("ab-a").value = original;
    $("ab-b").value = r.id;
    ab.defaulted = true;
    ab.view = null;
    fillAbSeriesChoices();
    compareAb();
    return;
  }
}

function abLabel(id) {
  const r = ab.rows.get(id);
  const of = r ? rerunOf(r) : null;
  return of ? `${id} (re-run of ${sessionIdOf(of)})` : id;
}

async function compareAb() {
  const ids = [$("ab-a").value, $("ab-b").value];
  $("ab-custom").hidden = $("ab-series").value !== CUSTOM;
  if (!ids[0] || !ids[1]) { sayAb("choose two finished sessions", true); return; }
  if (ids[0] === ids[1]) { sayAb("choose two different sessions", true); return; }
  const series = chosenSeries($("ab-series"), $("ab-topic"), $("ab-field"));
  if (!series) { sayAb("give a topic and a field, then Compare", true); return; }
  const s = series[0];
  const token = ++ab.token;
  const view = ab.view;
  const known = ids.every((id) => ab.epochs.has(id));
  const origin = known ? Math.min(...ids.map((id) => ab.epochs.get(id))) : 0;
  const fetchOne = (id) => {
    const q = new URLSearchParams({ topic: s.topic, field: s.field, bins: String(ab.plot.bins()) });
    if (view && known) {
      const off = ab.epochs.get(id) - origin;
      const dur = ab.rows.has(id) ? ab.rows.get(id).duration_s : null;
      const s0 = Math.max(0, view[0] - off), s1 = view[1] - off;
      if (s1 <= 0 || (dur !== null && s0 >= dur)) return Promise.resolve(null);  // outside this one
      q.set("start_s", s0.toFixed(6));
      q.set("end_s", s1.toFixed(6));
    }
    return api("GET", `/api/recordings/${encodeURIComponent(id)}/series?${q}`);
  };
  text($("ab-info"), "loading…");
  const got = await Promise.allSettled(ids.map(fetchOne));
  if (token !== ab.token) return;
  const failed = got.map((g, i) => [g, ids[i]]).filter(([g]) => g.status === "rejected");
  sayAb(failed.map(([g, id]) => `${id}: ${errText(g.reason)}`).join(" · "), failed.length > 0);
  for (const [i, g] of got.entries()) if (g.status === "fulfilled" && g.value) ab.epochs.set(ids[i], g.value.start_epoch_s);
  const ok = got.map((g, i) => [g, ids[i], i]).filter(([g]) => g.status === "fulfilled");
  if (!ok.length) { text($("ab-info"), ""); return; }
  const epochs = ok.filter(([g]) => g.value).map(([g]) => g.value.start_epoch_s);
  const zero = known ? origin : Math.min(...epochs);
  const empty = { full_rate: true, bin_width_s: 0, samples: 0, start_s: 0, end_s: 0, t_s: [], min: [], max: [], last: [] };
  const layers = ok.map(([g, id, i]) => ({
    label: `${"AB"[i]}: ${abLabel(id)}`, colour: AB_COLOURS[i], width: i === 0 ? 2 : 1.5, session: id,
    offset_s: g.value ? g.value.start_epoch_s - zero : 0, data: g.value || empty,
  }));
  const drawn = layers.filter((l) => l.data.t_s.length || l.data.end_s > l.data.start_s);
  const shown = view && known ? view : [Math.min(...drawn.map((l) => l.offset_s + l.data.start_s)),
    Math.max(...drawn.map((l) => l.offset_s + l.data.end_s))];
  if (!(shown[1] > shown[0])) { text($("ab-info"), "nothing to show in this window"); return; }
  ab.plot.setData(layers, shown);
  $("ab-plot").dataset.sessions = layers.map((l) => l.session).join(",");
  legend("ab-legend", layers);
  text($("ab-info"), `${s.topic}: ${s.field} · ${describeSeries(layers.map((l) => l.data).filter((d) => d !== empty), shown)}`);
}

for (const id of ["ab-a", "ab-b"]) {
  $(id).addEventListener("change", () => {
    ab.touched = true;
    ab.view = null;
    fillAbSeriesChoices();
    compareAb();
  });
}
$("ab-series").addEventListener("change", () => {
  $("ab-custom").hidden = $("ab-series").value !== CUSTOM;
  if ($("ab-series").value !== CUSTOM) compareAb();
  else sayAb("give a topic and a field, then Compare");
});
$("ab-compare").addEventListener("click", () => compareAb());
$("ab-whole").addEventListener("click", () => { ab.view = null; compareAb(); });
fillTimelineChoices();
fillAbSeriesChoices();

refreshRecordings();
setInterval(refreshRecordings, REC_LIST_REFRESH_MS);

init();
