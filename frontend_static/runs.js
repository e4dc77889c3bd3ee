// needlebench console, issue 9: the plan editor, the run queue and the run panel. Loaded after
// lock.js (whose window.needlebench.api sends every request with this tab's token and lease)
// and before console.js, which hands each telemetry message to window.needlebench.telemetry.
"use strict";

(() => {
  const { api, store } = window.needlebench;

  // ---- Small helpers (dom.js has $, text, sayIn, el, clockText)
  function durationText(s) {
    if (s === null || s === undefined || !Number.isFinite(s)) return "—";
    if (s < 60) return `${Number(s.toFixed(1))} s`;
    if (s < 3600) return `${Math.floor(s / 60)} min ${Math.round(s % 60)} s`;
    return `${Math.floor(s / 3600)} h ${Math.round((s % 3600) / 60)} min`;
  }

  // ---- Plan editor: load a file or paste, Validate, Queue. The editor's text goes to the
  // server as it is (YAML, and JSON is YAML): PyYAML reads it there, as `needlebench plan
  // validate FILE` reads a file, and every problem in the report names its path and its line in
  // that text. A queue refusal (422) carries the same report.
  const DRAFT_KEY = "needlebench.plan-draft";
  const PLAN_TYPE = "application/yaml";
  let checked = null;  // the text the report on screen is about

  function saveDraft() { store.set(DRAFT_KEY, $("plan-text").value); }

  function markStale() {
    $("plan-report").classList.toggle("stale", checked !== null && checked !== $("plan-text").value);
  }

  // the editor's text, or null after saying there is nothing to send
  function editorText() {
    const source = $("plan-text").value;
    if (source.trim() !== "") return source;
    sayIn("plan-message", "the editor is empty: load a plan file or paste one", true);
    return null;
  }

  function problemItem(p) {
    const where = el("span", { class: "where" });
    if (p.line) where.append(el("button", { type: "button", class: "line", dataset: { line: String(p.line) } }, `line ${p.line}`));
    // a text that cannot be read names the body, not a place in the plan
    if (p.path && p.code !== "file") where.append(el("code", {}, p.path));
    const count = p.count > 1 ? ` (×${p.count})` : "";
    return el("li", { dataset: { code: p.code || "", line: p.line ? String(p.line) : "", path: p.path || "" } },
      where, ` ${p.message}${count}`);
  }

  function renderReport(source, report) {
    const problems = report.problems || [];
    const warnings = report.warnings || [];
    const verdict = problems.some((p) => p.code === "file") ? "does not parse" : "not valid";
    const summary = report.ok
      ? `valid${report.bench ? ` for ${report.bench}` : ""}: ${report.step_count} steps, at most ` +
        `${durationText(report.estimated_duration_s)}` +
        (report.open_ended && report.open_ended.length ? ` (plus ${report.open_ended.length} open-ended wait)` : "")
      : `${verdict}: ${problems.length} problem${problems.length === 1 ? "" : "s"}`;
    const box = $("plan-verdict");
    box.textContent = summary;
    box.dataset.ok = String(Boolean(report.ok));
    $("plan-problems").replaceChildren(...problems.map(problemItem));
    $("plan-warnings").replaceChildren(...warnings.map(problemItem));
    $("plan-warnings-box").hidden = warnings.length === 0;
    $("plan-report").hidden = false;
    checked = source;
    markStale();  // edited while the server was reading it
  }

  async function validatePlan() {
    const source = editorText();
    if (source === null) return;
    sayIn("plan-message", "validating…");
    try {
      renderReport(source, await api("POST", "/api/plans/validate", source, PLAN_TYPE));
      sayIn("plan-message", "");
    } catch (err) { sayIn("plan-message", `not validated: ${err.message}`, true); }
  }

  async function queuePlan() {
    const source = editorText();
    if (source === null) return;
    try {
      const item = await api("POST", "/api/queue", source, PLAN_TYPE);
      const bound = item.estimated_duration_s === undefined ? "" : `, at most ${durationText(item.estimated_duration_s)}`;
      sayIn("plan-message", `queued ${item.id}: ${item.name} (${item.step_count} steps${bound})`);
      refreshQueue();
    } catch (err) {
      const report = err.status === 422 && err.detail && err.detail.report;
      if (report) renderReport(source, report);
      sayIn("plan-message", `not queued: ${report ? err.detail.message || "the plan is not valid" : err.message}`, true);
    }
  }

  async function loadPlanFile() {
    const file = $("plan-file").files[0];
    if (!file) return;
    try {
      $("plan-text").value = await file.text();
      saveDraft();
      checked = null;
      $("plan-report").hidden = true;
      sayIn("plan-message", `loaded ${file.name}: Validate to check it against this bench`);
    } catch (err) { sayIn("plan-message", `cannot read ${file.name}: ${err.message}`, true); }
  }

  // a click on a problem's line selects that line in the editor
  function showLine(line) {
    const area = $("plan-text");
    const rows = area.value.split("\n");
    const start = rows.slice(0, line - 1).reduce((n, r) => n + r.length + 1, 0);
    area.focus();
    area.setSelectionRange(start, start + (rows[line - 1] || "").length);
    const lineHeight = area.scrollHeight / Math.max(rows.length, 1);
    area.scrollTop = Math.max(0, (line - 3) * lineHeight);
  }

  // ---- Queue: the plans waiting, each with a remove button; refreshed after every change this
  // console makes and when the telemetry's queue length changes (another client's change).
  let queueSeen = null;  // the queue length the telemetry last said
  let queueLoading = false;
  let queueAgain = false;  // asked for while loading: load once more after

  function queueRow(item) {
    const remove = el("button", { type: "button", class: "remove", dataset: { remove: item.id },
      title: "take this plan off the queue" }, "Remove");
    return el("tr", { dataset: { queue: item.id } },
      el("td", { class: "id" }, item.id), el("td", { class: "name" }, item.name || "—"),
      el("td", { class: "num steps" }, String(item.step_count)),
      el("td", { class: "num duration" }, durationText(item.estimated_duration_s)),
      el("td", { class: "added" }, clockText(item.added_at_epoch_s)), el("td", {}, remove));
  }

  async function refreshQueue() {
    if (queueLoading) { queueAgain = true; return; }
    queueLoading = true;
    try {
      const q = await api("GET", "/api/queue");
      $("queue-list").querySelector("tbody").replaceChildren(...q.items.map(queueRow));
      $("queue-none").hidden = q.items.length > 0;
    } catch (err) {
      sayIn("queue-message", `cannot list the queue: ${err.message}`, true);
    } finally { queueLoading = false; }
    if (queueAgain) { queueAgain = false; refreshQueue(); }
  }

  async function removeQueued(id) {
    try {
      const item = await api("DELETE", `/api/queue/${encodeURIComponent(id)}`);
      sayIn("queue-message", `removed ${item.id}: ${item.name}`);
    } catch (err) { sayIn("queue-message", `not removed: ${err.message}`, true); }
    refreshQueue();
  }

  // ---- Run panel: the engine's state from telemetry (its `run` field), the buttons the
  // engine allows now, the prompt of a wait_operator step, the interlock that acted, the run's
  // events; the runs so far from GET /api/runs whenever a run starts or ends.
  const RUN_EVENTS_KEPT = 200;
  const ACTIVE = new Set(["running", "pausing", "paused", "resuming", "stopping", "aborting"]);
  let lastRun = null;  // the latest telemetry `run`
  let eventSeq = -1;
  const runStarts = new Map();  // run id -> the bench time of its first event seen
  let commandBusy = false;

  function progressText(run) {
    const p = run.progress;
    const step = run.current_step;
    if (!p) return "—";
    const at = step ? `step ${step.index + 1} of ${p.step_count}: ${step.kind} (${step.path})`
      : `${p.step_index} of ${p.step_count} steps done`;
    return `${at} · ${Math.round((p.fraction || 0) * 100)} %`;
  }

  function renderButtons(run) {
    const allowed = new Set((run && run.allowed) || []);
    for (const button of document.querySelectorAll("#run-buttons button[data-event]")) {
      button.disabled = commandBusy || !allowed.has(button.dataset.event);
    }
  }

  function renderEvents(events) {
    const list = $("run-events");
    if (events.length && events[events.length - 1].seq < eventSeq) {  // the engine started again
      list.replaceChildren();
      eventSeq = -1;
    }
    const fresh = events.filter((e) => e.seq > eventSeq);
    if (!fresh.length) return;
    const atEnd = list.scrollTop + list.clientHeight >= list.scrollHeight - 4;
    // the telemetry carries the last 20: more between two messages are counted, not hidden
    const missed = eventSeq >= 0 ? fresh[0].seq - eventSeq - 1 : 0;
    if (missed > 0) {
      list.append(el("li", { class: "missed" },
        `${missed} event${missed === 1 ? "" : "s"} came too fast to show here (GET /api/runs/{id} lists them all)`));
    }
    eventSeq = fresh[fresh.length - 1].seq;
    for (const e of fresh) {
      // the bench clock's time, from the run's first event seen: when in the run it happened
      const key = e.run_id || "";
      if (!runStarts.has(key)) runStarts.set(key, e.t_s);
      list.append(el("li", { dataset: { kind: e.kind, seq: String(e.seq), run: key } },
        el("span", { class: "at" }, `${(e.t_s - runStarts.get(key)).toFixed(1)} s`),
        el("span", { class: "kind" }, e.kind), ` ${e.message}`));
    }
    while (list.childElementCount > RUN_EVENTS_KEPT) list.firstElementChild.remove();
    if (atEnd) list.scrollTop = list.scrollHeight;
    $("run-events-none").hidden = true;
  }

  function renderRunTelemetry(run) {
    const panel = $("runs-panel");
    if (!run) {  // a replay, or a core without the run engine
      text($("run-state"), "not served");
      panel.dataset.state = "none";
      renderButtons(null);
      return;
    }
    const previous = lastRun;
    lastRun = run;
    panel.dataset.state = run.state;
    text($("run-state"), run.state);
    $("run-state").dataset.state = run.state;
    text($("run-id"), run.run_id || "");
    text($("run-plan"), run.plan_name || "—");
    const progress = $("run-progress");
    const fraction = run.progress ? run.progress.fraction || 0 : 0;
    if (progress.value !== fraction) progress.value = fraction;
    text($("run-step"), run.run_id ? progressText(run) : "—");
    $("run-prompt-box").hidden = !run.prompt;
    text($("run-prompt"), run.prompt || "");
    const lock = run.interlock;
    $("run-interlock").hidden = !lock;
    text($("run-interlock"), lock ? `interlock ${lock.name}: ${lock.reason}` : "");
    renderButtons(run);
    renderEvents(run.events || []);
    updateRunRow(run);
    if (run.queue_length !== queueSeen) { queueSeen = run.queue_length; refreshQueue(); }
    if (!previous || previous.run_id !== run.run_id || ACTIVE.has(previous.state) !== ACTIVE.has(run.state)) {
      refreshRuns();
    }
  }

  // the engine's operator requests (its `allowed`) and their endpoints
  const RUN_REQUESTS = { start: "start", pause: "pause", pause_now: "pause", resume: "resume",
    stop: "stop", abort: "abort", reset: "reset", confirm: "confirm" };

  async function runCommand(event) {
    const body = event === "pause" || event === "pause_now" ? { immediate: event === "pause_now" }
      : event === "confirm" && lastRun && lastRun.run_id ? { run_id: lastRun.run_id } : undefined;
    commandBusy = true;
    renderButtons(lastRun);
    try {
      const status = await api("POST", `/api/runs/${RUN_REQUESTS[event]}`, body);
      sayIn("run-message", `${event}: the engine is ${status.state}`);
      if (event === "start") refreshQueue();
    } catch (err) {
      sayIn("run-message", `${event} refused: ${err.message}`, true);
    } finally {
      commandBusy = false;
      renderButtons(lastRun);
    }
  }

  function outcomeText(r) { return r.outcome || r.state; }

  function runRow(r) {
    const p = r.progress || {};
    return el("tr", { dataset: { run: r.id, outcome: r.outcome || "", state: r.state } },
      el("td", { class: "id" }, r.id), el("td", { class: "name" }, r.plan_name),
      el("td", { class: "outcome", title: r.error || "" }, outcomeText(r)),
      el("td", { class: "num progress" }, `${p.step_index ?? 0}/${p.step_count ?? 0}`),
      el("td", { class: "started" }, clockText(r.started_at_epoch_s)),
      el("td", { class: "session" }, r.session || "—"));
  }

  // the active run's row follows the telemetry between the list's refreshes
  function updateRunRow(run) {
    const row = run.run_id && $("runs-list").querySelector(`tr[data-run="${CSS.escape(run.run_id)}"]`);
    if (!row || !run.progress) return;
    row.dataset.state = run.state;
    text(row.querySelector(".outcome"), run.state);
    text(row.querySelector(".progress"), `${run.progress.step_index}/${run.progress.step_count}`);
  }

  async function refreshRuns() {
    try {
      const { runs } = await api("GET", "/api/runs");
      $("runs-list").querySelector("tbody").replaceChildren(...runs.slice(-10).reverse().map(runRow));
      $("runs-none").hidden = runs.length > 0;
    } catch (err) {
      if (err.status !== 404) sayIn("run-message", `cannot list the runs: ${err.message}`, true);
    }
  }

  // ---- Wiring
  function wire() {
    $("plan-text").value = store.get(DRAFT_KEY) || "";
    $("plan-text").addEventListener("input", () => { saveDraft(); markStale(); });
    $("plan-file").addEventListener("change", loadPlanFile);
    $("plan-validate").addEventListener("click", validatePlan);
    $("plan-queue").addEventListener("click", queuePlan);
    for (const list of [$("plan-problems"), $("plan-warnings")]) {
      list.addEventListener("click", (ev) => {
        const b = ev.target.closest("button[data-line]");
        if (b) showLine(Number(b.dataset.line));
      });
    }
    $("queue-list").addEventListener("click", (ev) => {
      const b = ev.target.closest("button[data-remove]");
      if (b && !b.disabled) { b.disabled = true; removeQueued(b.dataset.remove); }
    });
    for (const b of document.querySelectorAll("#run-buttons button[data-event], #run-confirm")) {
      b.addEventListener("click", () => runCommand(b.dataset.event));
    }
    // the queue and the runs are asked for once the telemetry shows a run engine (a replay
    // has none, and would answer 409)
    window.needlebench.telemetry = (msg) => renderRunTelemetry(msg.run || null);
  }

  if ($("runs-panel")) wire();
})();
