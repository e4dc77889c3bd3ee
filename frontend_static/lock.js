// needlebench console, issue 9: access and control. The first script the page loads, so that
// this tab's token is on every request from the first one (a fetch wrapper) and on the
// telemetry WebSocket (console.js asks window.needlebench.socketUrl for its URL); the login box;
// the control lock, whose lease goes on every request while this tab holds it. It publishes
// window.needlebench: socketUrl, api (the JSON client every panel of runs.js uses), store (this
// tab's storage) and telemetry (a no-op until runs.js sets it).
"use strict";

(() => {

  // ---- Credentials: the token (sessionStorage: this tab, until it closes) goes on every request
  // to this origin as the bearer header, and on the WebSocket as ?token=; the control lock's
  // lease as X-Control-Lease. A 401 from anywhere opens the login box. Logging in also asks the
  // server for its login cookie (POST /api/auth/session), which is what images and download
  // links, which send no headers, are read with.
  const TOKEN_KEY = "needlebench.token";
  const CLIENT_KEY = "needlebench.client";
  // this tab's storage; a page without an origin has none (and a token is then not kept)
  const store = (() => {
    let s = null;
    try { s = window.sessionStorage || null; } catch (_) { s = null; }
    return {
      get: (key) => (s ? s.getItem(key) : null),
      set: (key, value) => { if (s) s.setItem(key, value); },
      remove: (key) => { if (s) s.removeItem(key); },
    };
  })();
  const nativeFetch = window.fetch.bind(window);
  let lease = null;  // the control lock's, while this tab holds it

  function token() { return store.get(TOKEN_KEY); }

  function sameOrigin(input) {
    const url = typeof input === "string" || input instanceof URL ? input : input.url;
    return new URL(url, location.href).origin === location.origin;
  }

  function withCredentials(input, init) {
    const t = token();
    if ((!t && !lease) || !sameOrigin(input)) return init || {};
    const headers = new Headers((init && init.headers) || (input instanceof Request ? input.headers : undefined));
    if (t && !headers.has("Authorization")) headers.set("Authorization", `Bearer ${t}`);
    if (lease && !headers.has("X-Control-Lease")) headers.set("X-Control-Lease", lease);
    return { ...(init || {}), headers };
  }

  window.fetch = async (input, init) => {
    const res = await nativeFetch(input, withCredentials(input, init));
    if (res.status === 401 && sameOrigin(input)) askForToken(res.clone());
    return res;
  };

  function socketUrl(path) {
    const proto = location.protocol === "https:" ? "wss" : "ws";
    const t = token();
    return `${proto}://${location.host}${path}${t ? `?token=${encodeURIComponent(t)}` : ""}`;
  }

  // JSON out (or, with another content type, the body as it is: a plan's YAML text) and JSON
  // back; an error carries the status and the server's detail (an object for some 422s)
  async function api(method, path, body, contentType = "application/json") {
    const json = contentType === "application/json";
    const res = await fetch(path, {
      method,
      headers: body !== undefined ? { "Content-Type": contentType } : {},
      body: body === undefined ? undefined : json ? JSON.stringify(body) : body,
    });
    let data = null;
    try { data = await res.json(); } catch (_) { data = null; }
    if (!res.ok) {
      const detail = data && data.detail !== undefined ? data.detail : res.statusText;
      const err = new Error(`${res.status}: ${detailText(detail)}`);
      err.status = res.status;
      err.detail = detail;
      throw err;
    }
    return data;
  }

  function detailText(detail) {
    if (Array.isArray(detail)) {  // FastAPI's request validation errors
      return detail.map((d) => {
        const where = (d.loc || []).slice(1).join(".");
        return where ? `${where}: ${d.msg}` : d.msg;
      }).join("; ");
    }
    if (detail && typeof detail === "object") return detail.message || JSON.stringify(detail);
    return String(detail);
  }

  // ---- Login: asked for when the server answers 401 or says this tab is anonymous
  let loginAsked = false;

  async function askForToken(res) {
    if (loginAsked || !$("login")) return;
    loginAsked = true;
    let detail = "";
    if (res) {
      try { detail = (await res.json()).detail || ""; } catch (_) { detail = ""; }
    }
    const had = token() !== null;
    $("login").hidden = false;
    const why = detail ? `: ${detail}` : "";
    sayIn("login-message", had ? `the server refused this tab's token (401${why}): give another`
      : res ? `this server asks for a token (401${why})` : "this server asks for a token", had);
    $("login-token").focus();
  }

  // GET /api/auth says whether the server wants tokens and who this tab is
  async function whoami() {
    let me;
    try { me = await api("GET", "/api/auth"); } catch (_) { return; }
    if (me.mode !== "tokens") return;
    const box = $("whoami");
    box.hidden = false;
    box.textContent = me.authenticated ? `${me.name} (${me.role})`
      : `not logged in (${me.anonymous === "none" ? "nothing" : me.anonymous} without a token)`;
    $("logout").hidden = !me.authenticated && token() === null;
    if (!me.authenticated) askForToken(null);
  }

  async function login(ev) {
    ev.preventDefault();
    const t = $("login-token").value.trim();
    if (!t) { sayIn("login-message", "paste the token the bench's operator gave you", true); return; }
    const headers = { Authorization: `Bearer ${t}` };
    let me = null;
    try { me = await (await nativeFetch("/api/auth", { headers })).json(); } catch (_) { me = null; }
    if (!me || !me.authenticated) { sayIn("login-message", "that token is not accepted", true); return; }
    await nativeFetch("/api/auth/session", { method: "POST", headers }).catch(() => null);
    store.set(TOKEN_KEY, t);
    location.reload();  // every panel starts again with the token, the WebSocket too
  }

  async function logout() {
    await fetch("/api/auth/session", { method: "DELETE" }).catch(() => null);
    store.remove(TOKEN_KEY);
    location.reload();
  }

  // ---- Control lock: who holds it; take and release; while this tab holds it, a heartbeat
  // every second (a lapsed heartbeat drops the lock and halts motion). The beat comes from a
  // worker's timer: a background tab's timers are throttled to one a minute after five
  // minutes, a worker's are not.
  const HEARTBEAT_MS = 1000;
  const LOCK_POLL_MS = 3000;
  let lockHeld = false;
  let lockServed = true;  // false: this server has no lock, or wants a token this tab lacks
  let beat = null;  // the heartbeat under way, if one is
  let releasing = false;

  function clientName() {
    let name = store.get(CLIENT_KEY);
    if (!name) {
      name = `console-${Math.random().toString(16).slice(2, 8)}`;
      store.set(CLIENT_KEY, name);
    }
    return name;
  }

  function renderLock(status) {
    const h = status.holder;
    lockHeld = Boolean(status.you_hold);
    if (!lockHeld) lease = null;
    const box = $("lock");
    box.hidden = false;
    box.dataset.lock = lockHeld ? "mine" : h ? "other" : "free";
    text($("lock-status"), lockHeld ? `control: this console (${h.client})`
      : h ? `control: ${h.client} (${h.who}, ${h.role})` : "control: free");
    const lapse = status.last_lapse;
    box.title = h ? `heartbeat ${h.heartbeat_age_s.toFixed(1)} s ago; lapses after ${status.timeout_s} s`
      : lapse ? `last holder ${lapse.client} lapsed at ${clockText(lapse.at_epoch_s)}: ${lapse.halt.detail || ""}` : "";
    $("lock-take").hidden = lockHeld;
    $("lock-take").textContent = h && !lockHeld ? "Take over" : "Take control";
    $("lock-take").dataset.takeover = String(Boolean(h && !lockHeld));
    $("lock-release").hidden = !lockHeld;
  }

  function sayLock(message) {
    text($("lock-status"), message);
    $("lock").title = message;
  }

  async function refreshLock() {
    if (!lockServed) return;
    try { renderLock(await api("GET", "/api/control/lock")); }
    catch (err) {
      if (err.status === 404 || err.status === 401) { lockServed = false; $("lock").hidden = true; }
      else $("lock").title = `lock status: ${err.message}`;
    }
  }

  async function takeLock() {
    const takeover = $("lock-take").dataset.takeover === "true";
    try {
      const grant = await api("POST", "/api/control/lock", { client: clientName(), takeover });
      lease = grant.lease;
      renderLock(grant);
    } catch (err) { sayLock(`control: not taken (${err.message})`); }
  }

  // no heartbeat goes out while the lock is given back, and the one under way lands first: one
  // that reached the server after the release would find no lock, and say it was lost
  async function releaseLock() {
    releasing = true;
    try {
      await beat;
      renderLock(await api("DELETE", "/api/control/lock"));
    } catch (err) { sayLock(`control: not released (${err.message})`); refreshLock(); }
    finally { releasing = false; }
  }

  function heartbeat() {
    if (!lockHeld || beat || releasing) return;
    beat = (async () => {
      try { renderLock(await api("POST", "/api/control/heartbeat")); }
      catch (err) {
        lockHeld = false;
        lease = null;
        sayLock(`control: lost (${err.message})`);
        setTimeout(refreshLock, LOCK_POLL_MS);
      } finally { beat = null; }
    })();
  }

  function startTicks() {
    let worker = null;
    try {
      const source = `setInterval(() => postMessage(0), ${HEARTBEAT_MS});`;
      worker = new Worker(URL.createObjectURL(new Blob([source], { type: "text/javascript" })));
      worker.onmessage = () => heartbeat();
    } catch (_) {
      worker = null;
    }
    if (!worker) setInterval(heartbeat, HEARTBEAT_MS);
    setInterval(() => { if (!lockHeld) refreshLock(); }, LOCK_POLL_MS);
  }

  // a closing tab gives the lock back rather than leave it to lapse (and halt motion)
  function releaseOnExit() {
    if (!lockHeld) return;
    nativeFetch("/api/control/lock", withCredentials("/api/control/lock", { method: "DELETE", keepalive: true }));
  }

  // ---- Wiring
  function wire() {
    $("login-form").addEventListener("submit", login);
    $("logout").addEventListener("click", logout);
    $("logout").hidden = token() === null;
    $("lock-take").addEventListener("click", takeLock);
    $("lock-release").addEventListener("click", releaseLock);
    window.addEventListener("pagehide", releaseOnExit);
    refreshLock();
    whoami();
    startTicks();
  }

  window.needlebench = { socketUrl, api, store, telemetry() {} };
  if ($("lock")) wire();
})();
