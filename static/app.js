// pongbot operator page: plain JS, no build step.
// Watching needs nothing; changes send the operator token (X-Operator-Token). The token is
// taken from the URL fragment (#token=...) that `pongbot serve` prints, or typed in.
"use strict";

const $ = (id) => document.getElementById(id);
const state = {
  token: "", simulatedRig: null, ws: null, wsBackoff: 500, frames: [], status: null, mode: null,
  hitHistory: [],          // [{hit: bool}], newest last
  traces: new Map(),       // trace_id -> [{t, x, z, ti}]
  errPoints: [],           // [{tti, err}]
  sliders: {},
  sliderShow: {},          // name -> show(value) unless the operator is dragging it
  lastTelemetryMs: null,   // performance.now() of the newest telemetry message
  wsOpenMs: null,          // performance.now() when the socket last opened (null: not open)
  wsWasClosed: false, followingIdent: false,
  estopUnsent: null,       // why an e-stop pressed here did not go through (banner text)
  estopPending: false,     // an e-stop request on its way
};

//: after our own mode switch, telemetry with another mode is taken as in flight for this long
const MODE_HOLD_MS = 1000;
//: no appliance status for this long while connected: poll /api/status instead
const STATUS_STALE_MS = 3000;
//: no telemetry for this long while connected: the loop is stalled, not "live"
const STALL_MS = 2000;
//: a slider moved this recently is the operator's: a refresh does not set it
const SLIDER_HOLD_MS = 1500;
//: an e-stop request without an answer by then is given up: "use the robot's own e-stop"
const ESTOP_TIMEOUT_MS = 2000;

// the E-STOP button works before anything else is set up (a bad link, a failed start-up
// request): this script runs at the end of the body, so the button exists already
$("estop").onclick = estop;

// ------------------------------------------------------------------ token
// the token is kept in localStorage; a browser that refuses it (privacy mode, storage
// off) keeps it for this page only, and says so
function keptToken() {
  try { return localStorage.getItem("pongbot-token") || ""; }
  catch (e) { tokenProblem(`the browser keeps no operator token (${e.message})`); return ""; }
}
function keepToken(token) {
  try { localStorage.setItem("pongbot-token", token); }
  catch (e) {
    tokenProblem(`the operator token cannot be kept in this browser (${e.message}): it ` +
      "lasts until this page is reloaded");
  }
}
function tokenProblem(text) {
  $("readonly").title = text;
  flash(text, true, 20000);
}

// The server refused this page's token (403): after a restart in development mode the
// appliance has a new one. The page is view-only until the right token is given.
function tokenRefused() {
  const hint = "the operator token was refused: if the appliance restarted, it has a new " +
    "one (development mode makes one per run): open the link it printed (…/#token=…) or " +
    "type the token in the operator token field";
  $("readonly").classList.remove("hidden");
  $("readonly").title = hint;
  return hint;
}

function initToken() {
  const m = location.hash.match(/token=([^&]*)/);
  if (m) {
    let token = "";
    try { token = decodeURIComponent(m[1]).trim(); }
    catch (_) {
      tokenProblem("the link's operator token is malformed (not URL-encoded text): type " +
        "the token in the operator token field");
    }
    if (token) { state.token = token; keepToken(token); }
    try { history.replaceState(null, "", location.pathname + location.search); }
    catch (_) { /* the token stays in the address bar */ }
  }
  if (!state.token) state.token = keptToken();
  $("token").value = state.token;
  $("readonly").classList.toggle("hidden", !!state.token);
  $("token").addEventListener("change", (e) => {
    state.token = e.target.value.trim();
    keepToken(state.token);
    $("readonly").classList.toggle("hidden", !!state.token);
  });
}

// ------------------------------------------------------------------ http
// An error thrown here has `status` when the server answered (HTTP 4xx/5xx), none when
// no answer came (the network, or `timeoutMs` passed: then `timedOut`).
async function api(method, path, body, needToken = true, timeoutMs = 0) {
  const headers = { "Content-Type": "application/json" };
  if (needToken && state.token) headers["X-Operator-Token"] = state.token;
  const ctl = timeoutMs ? new AbortController() : null;
  const timer = ctl ? setTimeout(() => ctl.abort(), timeoutMs) : null;
  try {
    let res;
    let data = null;
    try {
      res = await fetch(path, {
        method, headers, body: body === undefined ? undefined : JSON.stringify(body),
        signal: ctl ? ctl.signal : undefined,
      });
      try { data = await res.json(); } catch (_) { /* empty body */ }
    } catch (e) {
      if (!ctl || !ctl.signal.aborted) throw e;
      const err = new Error(`no answer within ${(timeoutMs / 1000).toFixed(0)} s`);
      err.timedOut = true;
      throw err;
    }
    if (!res.ok) {
      const detail = data && data.detail ? data.detail : res.statusText;
      let text = `${res.status}: ${typeof detail === "string" ? detail : JSON.stringify(detail)}`;
      if (res.status === 403 && needToken) text += ` — ${tokenRefused()}`;
      const err = new Error(text);
      err.status = res.status;
      throw err;
    }
    return data;
  } finally {
    clearTimeout(timer);
  }
}

function flash(text, isError = true, showMs = 6000) {
  const el = $("msg");
  el.textContent = text;
  el.classList.toggle("hidden", !text);
  el.style.background = isError ? "#5a2a17" : "#1f4d2c";
  clearTimeout(flash.t);
  flash.t = setTimeout(() => el.classList.add("hidden"), showMs);
}

// ------------------------------------------------------------------ websocket
function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  // ?ack=1: the server sends at most a few messages ahead of our acknowledgements, so a
  // slow link shows the newest telemetry instead of a backlog held in socket buffers
  const ws = new WebSocket(`${proto}://${location.host}/ws/telemetry?ack=1`);
  state.ws = ws;
  let received = 0;
  ws.onopen = () => {
    state.wsBackoff = 500;
    state.wsOpenMs = performance.now();
    setPill("conn", "live", true);
    if (state.wsWasClosed) {  // the server (or its loop) may have restarted meanwhile
      state.wsWasClosed = false;
      reloadPreview();
      refreshSliders();
      refreshCalibration();  // (the robot model versions with it)
    }
  };
  ws.onclose = () => {
    state.wsWasClosed = true;
    state.wsOpenMs = null;
    setPill("conn", "disconnected", false);
    setPill("proc", "loop: unknown (server unreachable)", false);
    showTelemetryGap();
    setTimeout(connect, state.wsBackoff);
    state.wsBackoff = Math.min(state.wsBackoff * 2, 8000);
  };
  ws.onmessage = (ev) => {
    received += 1;
    if (ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ ack: received }));
    const msg = JSON.parse(ev.data);
    if (msg.type === "telemetry") onTelemetry(msg.data);
    else if (msg.type === "hit") onHit(msg.data);
    else if (msg.type === "appliance") onStatus(msg.data);
  };
}

// the telemetry pill when none comes: the socket closed (server unreachable), or open but
// the loop sends nothing (stalled, paused, down); telemetry flowing is shown by onTelemetry
function showTelemetryGap() {
  const now = performance.now();
  const last = state.lastTelemetryMs;
  const ago = last === null ? "" : ` for ${((now - last) / 1000).toFixed(0)} s`;
  if (!state.ws || state.ws.readyState !== WebSocket.OPEN) {
    setPill("fps", `no telemetry${ago} (disconnected)`, false);
  } else if (last !== null ? now - last > STALL_MS
    : state.wsOpenMs !== null && now - state.wsOpenMs > STALL_MS) {
    setPill("fps", `no telemetry${ago || " yet"}`, false);
  }
}

function setPill(id, text, ok) {
  const el = $(id);
  el.textContent = text;
  el.classList.toggle("ok", ok === true);
  el.classList.toggle("bad", ok === false);
}

const fmt = (v, d = 2) => (v === null || v === undefined ? "–" : Number(v).toFixed(d));

function onTelemetry(t) {
  const now = performance.now();
  state.frames.push(now);
  while (state.frames.length && now - state.frames[0] > 1000) state.frames.shift();
  state.lastTelemetryMs = now;
  $("fps").textContent = `telemetry ${state.frames.length}/s · frame ${t.seq}`;
  $("fps").classList.remove("bad");
  $("fps").dataset.seq = t.seq;
  followMode(t.mode);
  // with [reference] enabled: whether the fixed markers placed this image's lens
  const lens = t.lens_source === "reference" ? " · lens by the markers"
    : (t.reference_reject ? ` · lens by the robot's reports (markers: ${t.reference_reject})` : "");
  $("ball").textContent = (t.ball_xyz_robot
    ? `ball (${t.ball_xyz_robot.map((v) => fmt(v)).join(", ")}) m` : "no ball") + lens;
  if (t.impact) {
    const dtMs = (t.impact.t_s - t.t_s) * 1000;
    $("impact").textContent = dtMs >= 0
      ? `impact x=${fmt(t.impact.x_m)} z=${fmt(t.impact.z_m)} in ${fmt(dtMs, 0)} ms`
      : `last impact x=${fmt(t.impact.x_m)} z=${fmt(t.impact.z_m)} (${fmt(-dtMs / 1000, 1)} s ago)`;
    if (t.trace_id !== null && t.trace_id !== undefined) {
      if (!state.traces.has(t.trace_id)) state.traces.set(t.trace_id, []);
      state.traces.get(t.trace_id).push({ t: t.t_s, x: t.impact.x_m, z: t.impact.z_m, ti: t.impact.t_s });
      if (state.traces.size > 6) {  // finished traces: error vs the final estimate
        const [oldId, pts] = state.traces.entries().next().value;
        state.traces.delete(oldId);
        addErrorPoints(pts);
      }
    }
  } else {
    $("impact").textContent = "";
  }
  if (t.faults && t.faults.length) $("recent-faults").textContent = `frame ${t.seq}: ${t.faults.join("; ")}`;
}

function addErrorPoints(pts) {
  if (pts.length < 2) return;
  const last = pts[pts.length - 1];
  for (const p of pts) {
    state.errPoints.push({ tti: last.ti - p.t, err: Math.hypot(p.x - last.x, p.z - last.z) });
  }
  while (state.errPoints.length > 600) state.errPoints.shift();
  drawErr();
}

function onHit(h) {
  state.hitHistory.push(h);
  while (state.hitHistory.length > 200) state.hitHistory.shift();
  drawHits();
}

function onStatus(s) {
  state.status = s;
  state.lastStatusMs = performance.now();
  const p = s.process;
  setPill("proc", `loop: ${p.state}${p.restarts ? ` (restarts ${p.restarts})` : ""}`,
    p.state === "running");
  const loop = s.loop || {};
  // the banner: what is wrong *now*; recent loop messages go to the small line below it
  const faults = [];
  if (s.estop_latched) state.estopUnsent = null;  // the robot is e-stopped, whoever sent it
  showEstopLatched(!!s.estop_latched);
  if (state.estopPending && !s.estop_latched) faults.push("sending e-stop…");
  if (s.estop_latched) faults.push("EMERGENCY STOP active");
  else if (state.estopUnsent) faults.push(state.estopUnsent);
  if (p.state !== "running" && p.state !== "starting") faults.push(`loop ${p.state}`);
  if (s.fault) faults.push(s.fault);
  if (loop.camera_state && loop.camera_state !== "ok") faults.push(`camera ${loop.camera_state}`);
  if (loop.can_state && !["ok", "unknown"].includes(loop.can_state)) {
    faults.push(`CAN ${loop.can_state}${loop.can_error ? `: ${loop.can_error}` : ""}`);
  }
  if (["fault", "estop"].includes(loop.robot_status) && !s.estop_latched) {
    faults.push(`robot ${loop.robot_status}${loop.robot_fault ? ` (${loop.robot_fault})` : ""}`);
  }
  if (faults.length) showFault(faults.join(" · ")); else hideFault();
  if (s.settings_changed !== undefined && s.settings_changed !== null) {
    $("settings-state").textContent = s.settings_changed
      ? " (running: changed from the rig file's)" : " (running: the rig file's)";
  }
  $("recent-faults").textContent = (loop.faults || []).length
    ? `recent loop messages: ${loop.faults.slice(-3).join(" · ")}` : "";
  // the mode from the status only while no telemetry comes (the loop down): a status is
  // built apart from the telemetry stream and can be older than its newest record
  if (state.lastTelemetryMs === null || performance.now() - state.lastTelemetryMs > STALL_MS) {
    followMode(s.mode);
  }
  const h = s.hits || {};
  $("hits").textContent = h.hits ?? 0;
  $("balls").textContent = h.reachable ?? 0;
  $("win").textContent = h.window ?? 20;
  $("hitrate").textContent = h.hit_rate === null || h.hit_rate === undefined
    ? "–" : `${(100 * h.hit_rate).toFixed(0)} %`;
  $("hitrate-win").textContent = h.hit_rate_window === null || h.hit_rate_window === undefined
    ? "–" : `${(100 * h.hit_rate_window).toFixed(0)} %`;
  $("hit-mode").textContent = h.mode ? `(${h.mode})` : "";
  $("hit-mode").title = "the rate is per mode: the mode of the newest ball played" +
    Object.entries(h.by_mode || {}).map(([m, d]) =>
      `\n${m}: ${d.hits} / ${d.reachable}` +
      (d.hit_rate === null ? "" : ` (${(100 * d.hit_rate).toFixed(0)} %)`)).join("");
  $("calib-version").textContent = s.calibration_version ?? `unreadable: ${s.calibration_error}`;
  const rows = [["fps", fmt(loop.fps, 1)], ["overruns (late loop ticks)", loop.overruns ?? "–"],
    ["e2e latency ms (camera.latency_s + ours)", fmt(loop.e2e_latency_ms, 1)], ["camera", loop.camera_state ?? "–"],
    ["CAN", loop.can_state ?? "–"], ["robot", loop.robot_status ?? "–"],
    ["dropped telemetry", s.channel ? s.channel.loop_dropped : "–"],
    ["table bounce e / μ (rebounds learned)", loop.table_bounce
      ? `${fmt(loop.table_bounce.restitution, 3)} / ${fmt(loop.table_bounce.friction, 3)} ` +
        `(${loop.table_bounce.rebounds})` : "–"]];
  if (loop.reference) {  // [reference] enabled: how many images the markers placed
    const r = loop.reference;
    rows.push(["lens by the markers (newest images)", `${fmt(100 * r.share, 0)} % of ${r.images}` +
      (r.last_reject ? ` · last refusal: ${r.last_reject}` : "")]);
  }
  for (const [name, st] of Object.entries(loop.stages || {})) {
    rows.push([`${name} ms (mean/p95/worst)`, `${fmt(st.mean_ms)} / ${fmt(st.p95_ms)} / ${fmt(st.worst_ms)}`]);
  }
  fillTable($("stages"), rows);
  const frame = $("scene");
  if (s.viser_port && !frame.src) {
    frame.src = `${location.protocol}//${location.hostname}:${s.viser_port}/`;
    $("scene-note").innerHTML = `<a href="${frame.src}" target="_blank" rel="noopener">` +
      "open the 3-D scene in its own tab</a>";
  } else if (!s.viser_port) {
    frame.classList.add("hidden");
    $("scene-note").textContent =
      "3-D scene off (started with --no-scene or PONGBOT_SCENE=false)";
  }
}

// a latched e-stop (the status' estop_latched) shows on the header's E-STOP button too,
// next to the "live" and "loop" pills that still say the loop runs
function showEstopLatched(latched) {
  const b = $("estop");
  if (state.estopPending) return;  // "sending…" until the request ends
  b.classList.remove("sending");
  b.classList.toggle("latched", latched);
  b.dataset.state = latched ? "latched" : "";
  b.textContent = latched ? "E-STOP ACTIVE" : "E-STOP";
  b.title = latched ? "Emergency stop active: the robot is stopped; the banner's " +
    "\"Reset fault\" releases it (pressing again is allowed)" : "Emergency stop (always allowed)";
}

// a table's rows from [[cell, ...], ...]: a cell is text (shown as it is: server text such
// as a refusal reason may hold "<...>") or a DOM node
function fillTable(table, rows) {
  table.replaceChildren(...rows.map((cells) => {
    const tr = document.createElement("tr");
    for (const c of cells) {
      const td = document.createElement("td");
      if (c instanceof Node) td.appendChild(c); else td.textContent = String(c);
      tr.appendChild(td);
    }
    return tr;
  }));
}

function textEl(tag, text) {
  const e = document.createElement(tag);
  e.textContent = text;
  return e;
}

function showFault(text) {
  $("fault-text").textContent = text;
  $("fault").classList.remove("hidden");
}
function hideFault() { $("fault").classList.add("hidden"); }

// ------------------------------------------------------------------ controls
async function initModes() {
  const m = await api("GET", "/api/mode", undefined, false);
  const box = $("modes");
  box.innerHTML = "";
  for (const mode of m.modes) {
    const b = document.createElement("button");
    b.textContent = mode;
    b.dataset.mode = mode;
    if (mode === "identification") {
      // an experiment, not a mode switch (the loop refuses that): the same run as the
      // Calibration card's button, with its duration and axes
      b.title = "runs the white-noise identification (Calibration card: duration, axes)";
      b.onclick = () => {
        if ($("identify").disabled) { flash("identification: one is running already"); return; }
        startIdentification().then((started) => {
          if (!started) { flash($("calib-msg").textContent); return; }
          flash("identification: started; its progress and results are in the Calibration card",
            false);
          followIdentification();
        });
      };
      box.appendChild(b);
      continue;
    }
    b.onclick = async () => {
      try {
        const r = await api("PUT", "/api/mode", { mode });
        state.modeSetMs = performance.now();
        setModeUi(r.mode);
      } catch (e) { flash(`mode ${mode}: ${e.message}`); }
    };
    box.appendChild(b);
  }
  setModeUi(m.mode);
}

function followMode(mode) {
  // the loop's mode from telemetry (or the status while there is none): a record posted
  // before our own switch can still arrive after its reply (it travels the WebSocket, the
  // reply HTTP), so for MODE_HOLD_MS after it another mode is taken as in flight; a change
  // made elsewhere shows after that
  if (mode === undefined || mode === state.mode) return;
  if (performance.now() - (state.modeSetMs ?? -1e9) < MODE_HOLD_MS) return;
  setModeUi(mode);
}

function setModeUi(mode) {
  state.mode = mode;
  $("mode").textContent = mode;
  for (const b of $("modes").querySelectorAll("button")) {
    b.classList.toggle("active", b.dataset.mode === mode);
  }
}

async function initSliders() {
  const t = await api("GET", "/api/tracer", undefined, false);
  const box = $("sliders");
  box.innerHTML = "";
  for (const [name, r] of Object.entries(t.ranges)) {
    const div = document.createElement("div");
    div.className = "slider";
    const isBool = r.kind === "bool";
    div.innerHTML = isBool
      ? `<label for="sl-${name}">${name}</label>
         <input type="checkbox" id="sl-${name}"><output id="out-${name}"></output>`
      : `<label for="sl-${name}">${name}</label>
         <input type="range" id="sl-${name}" min="${r.min}" max="${r.max}" step="${r.step}">
         <output id="out-${name}"></output>`;
    box.appendChild(div);
    const input = div.querySelector("input");
    const out = div.querySelector("output");
    const show = (v) => {
      if (isBool) input.checked = !!v; else input.value = v;
      out.textContent = String(v);
    };
    show(t.tracer[name]);
    // "being dragged": a pointer held on it, or moved (keys, wheel) within SLIDER_HOLD_MS;
    // not focus, which a range input keeps after the operator lets go
    let held = false;
    let lastInputMs = -Infinity;
    input.addEventListener("pointerdown", () => { held = true; });
    for (const ev of ["pointerup", "pointercancel"]) {
      window.addEventListener(ev, () => { held = false; }, true);
    }
    state.sliderShow[name] = (v) => {
      if (!held && performance.now() - lastInputMs > SLIDER_HOLD_MS) show(v);
    };
    input.addEventListener("input", () => {
      lastInputMs = performance.now();
      out.textContent = isBool ? input.checked : input.value;
    });
    input.addEventListener("change", async () => {
      const v = isBool ? input.checked : Number(input.value);
      try {
        const res = await api("PATCH", "/api/tracer", { [name]: v });
        show(res.tracer[name]);
        flash(`${name} = ${res.tracer[name]}`, false);
      } catch (e) {
        flash(`${name}: ${e.message}`);
        const cur = await api("GET", "/api/tracer", undefined, false);
        show(cur.tracer[name]);
      }
    });
    state.sliders[name] = input;
  }
}

async function refreshSliders() {
  // the running values (another tab, a restarted server): every slider not being dragged
  try {
    const t = await api("GET", "/api/tracer", undefined, false);
    for (const [name, v] of Object.entries(t.tracer)) state.sliderShow[name]?.(v);
  } catch (_) { /* the next refresh */ }
}

function reloadPreview() {
  if (clicks.frameId) return;  // a still is up for the colour clicks: it stays
  $("preview").src = `/api/preview.mjpg?r=${Date.now()}`;
}

async function estop() {
  // shown at once; no answer within ESTOP_TIMEOUT_MS counts as not sent (the request is
  // aborted): the operator is told to use the robot's own e-stop instead of waiting
  state.estopPending = true;
  const b = $("estop");
  b.classList.add("sending");
  b.dataset.state = "sending";
  b.textContent = "SENDING…";
  showFault("sending e-stop…");
  let r = null;
  let err = null;
  try { r = await api("POST", "/api/estop", undefined, false, ESTOP_TIMEOUT_MS); }
  catch (e) { err = e; }
  state.estopPending = false;
  if (!err) {
    state.estopUnsent = null;
    showEstopLatched(true);
    showFault(`EMERGENCY STOP active — ${r.detail}`);
    return;
  }
  // stays on the banner until an e-stop or a reset goes through (or a status shows the
  // e-stop latched: a request that timed out may still have arrived)
  state.estopUnsent = (err.timedOut
    ? "an EMERGENCY STOP pressed here got no answer from the server: it may NOT have been sent"
    : "an EMERGENCY STOP pressed while the server was unreachable was NOT sent") +
    " — use the robot's own e-stop button";
  showEstopLatched(b.classList.contains("latched"));
  showFault(err.timedOut
    ? `EMERGENCY STOP NOT CONFIRMED: ${err.message} (it may not have been sent) — ` +
      "use the robot's own e-stop button"
    : `EMERGENCY STOP NOT SENT: the server cannot be reached (${err.message}) — ` +
      "use the robot's own e-stop button");
}

async function resetConfig() {
  if (!window.confirm("Back to the rig file's settings? The thresholds and other settings " +
      "changed on this page are dropped (calibration and robot model versions stay).")) return;
  try {
    await api("POST", "/api/config/reset");
    await refreshSliders();
    flash("running the rig file's settings", false);
  } catch (e) { flash(`rig file's settings: ${e.message}`); }
}

async function resetFault() {
  try {
    await api("POST", "/api/fault/reset");
    state.estopUnsent = null;
    showEstopLatched(false);
    hideFault();
    flash("fault reset; robot idle", false);
  } catch (e) { flash(`reset: ${e.message}`); }
}

// ------------------------------------------------------------------ calibration
async function refreshCalibration() {
  try {
    const c = await api("GET", "/api/calibration", undefined, false);
    $("calib-version").textContent = c.active.version;
    renderVersions($("calib-versions"), c.versions, () => "", async (v) => {
      try {
        await api("POST", `/api/calibration/activate/${v.version}`);
        flash(`calibration v${v.version} active`, false);
      } catch (e) { flash(`activate v${v.version}: ${e.message}`); }
      refreshCalibration();
    });
  } catch (e) { $("calib-msg").textContent = e.message; }
  refreshRobotModel();  // stored elsewhere too (another tab, the API, the command line)
}

// a list of stored versions (calibration, robot model): "vN — created (active)" + detail(v),
// and an "activate" button on every inactive one (any stored version can be made active)
function renderVersions(box, versions, detail, activate) {
  box.innerHTML = "";
  box.dataset.count = versions.length;
  for (const v of versions) {
    const li = document.createElement("li");
    li.dataset.version = v.version;
    li.classList.toggle("active", v.active);
    const txt = document.createElement("span");
    txt.textContent = `v${v.version} — ${v.created}${v.active ? " (active)" : ""}` + detail(v);
    li.appendChild(txt);
    if (!v.active) {
      const b = document.createElement("button");
      b.textContent = "activate";
      b.className = "mini";
      b.onclick = () => activate(v);
      li.appendChild(b);
    }
    box.appendChild(li);
  }
}

async function initWizard() {
  const box = $("wizard");
  let list;
  try { list = await api("GET", "/api/procedures", undefined, false); }
  catch (e) { box.textContent = `calibration procedures unavailable: ${e.message}`; return; }
  box.innerHTML = "";
  for (const p of list.procedures) {
    const b = document.createElement("button");
    b.textContent = p.name;
    // on real hardware only what takes its data from this rig (the colour table: by the
    // clicks below, not this button)
    const usable = !list.unavailable || (Boolean(p.on_any_rig) && p.name !== "colour");
    b.title = !usable ? list.unavailable
      : (list.unavailable ? `${p.calibrates}: ${p.on_any_rig}` : p.calibrates);
    b.dataset.proc = p.name;
    b.dataset.usable = usable ? "1" : "";
    b.disabled = !usable;
    b.onclick = () => runProcedure(p.name);
    box.appendChild(b);
  }
  if (list.unavailable) {  // real hardware: these would calibrate the simulator
    const note = document.createElement("p");
    note.className = "hint";
    note.id = "wizard-unavailable";
    note.textContent = `${list.unavailable}. On this rig: image-distance (a bar of the ` +
      "length below held square to the camera at the distance below, in the live image), " +
      "distortion (checkerboard views captured below, at least 3), offset (a ball hanging " +
      "still where the fields below say; the robot moves to a few poses around park), " +
      "optical-axis (a ball hanging still about 1 m in front of the camera; the robot moves " +
      "forward from four poses around park), table-height (the robot parks low and the " +
      "camera watches the bounces of balls served meanwhile, for the time below), " +
      "delay (from the live identification), delay-markers (the robot sweeps for 20 s " +
      "with the fixed reference markers in view), reference-survey (the same sweep finds " +
      "the markers' places from rough ones, and the delay), table-bounce (from the " +
      "rebounds the EKF " +
      "watched in ekf mode this session) and the colour table from clicks on the live " +
      "image (below).";
    box.appendChild(note);
  }
  state.simulatedRig = Boolean(list.simulated_rig);
  // the identification runs on the simulator there, live on this rig's camera and robot
  // (in real time) on real hardware
  $("identify").title = list.simulated_rig
    ? "on the simulator, faster than real time"
    : "live on this rig, in real time: hang a ball still about 1 m in front of the camera " +
      "first; the robot moves by centimetres around where it stands for the whole duration";
  $("ident-live-hint").classList.toggle("hidden", Boolean(list.simulated_rig));
  if (list.running) followRunningProcedure(list.running);  // started before this page
}

function showRunning(run, name) {
  // one look at the live procedure under way (GET /api/procedures' running)
  $("progress").value = run.progress;
  const what = { table_watch: "balls seen", marker_sweep: "images with the markers seen" }[
    run.experiment] || "poses measured";
  $("calib-msg").textContent = `${name}: running… ${(100 * run.progress).toFixed(0)} % · ` +
    `${run.samples} ${what}`;
}

// until a successful GET /api/procedures says no procedure runs, its progress (`run`: the
// last look, if any); a failed look (a Wi-Fi blip, a restarting server) proves nothing,
// so it says so and asks again
async function untilNoProcedureRuns(name, run) {
  for (;;) {
    if (run) showRunning(run, name);
    await new Promise((r) => setTimeout(r, 1000));
    try { run = (await api("GET", "/api/procedures", undefined, false)).running; }
    catch (e) {
      run = null;
      $("calib-msg").textContent = `${name}: status unknown, retrying… (${e.message})`;
      continue;
    }
    if (!run) return;
  }
}

async function followRunningProcedure(run) {
  // a survey or table watch that started before this page loaded: its progress and the
  // stop button until it ends (its answer goes to the page that asked; a stored result
  // shows in the versions list)
  const name = run.experiment.replace("_", " ");
  const bar = $("progress");
  bar.classList.remove("hidden");
  $("calib-stop").classList.remove("hidden");
  for (const b of $("wizard").querySelectorAll("button")) b.disabled = true;
  await untilNoProcedureRuns(name, run);
  for (const b of $("wizard").querySelectorAll("button")) b.disabled = !b.dataset.usable;
  $("calib-stop").classList.add("hidden");
  bar.classList.add("hidden");
  $("calib-msg").textContent = `${name}: ended (its result went to the page that started ` +
    "it; if it was stored, it is in the versions list)";
  refreshCalibration();
}

function showCalibResult(name, r) {
  // accepted value + quality, or the refusal reason; data-* for scripts and tests
  const el = $("calib-result");
  const val = Array.isArray(r.value) ? `(${r.value.map((v) => fmt(v, 3)).join(", ")})`
    : (typeof r.value === "number" ? fmt(r.value, 4) : String(r.value ?? "–"));
  el.className = `result ${r.accepted ? "accepted" : "refused"}`;
  el.dataset.procedure = name;
  el.dataset.accepted = r.accepted ? "true" : "false";
  el.dataset.value = JSON.stringify(r.value);
  el.dataset.savedVersion = r.saved_version ?? "";
  el.innerHTML = "";
  const head = document.createElement("div");
  head.append(textEl("b", name), `: ${r.accepted ? "ACCEPTED" : "REFUSED"}`);
  const body = document.createElement("div");
  body.textContent = `${r.parameter ?? "?"} = ${val}` +
    (Number.isFinite(r.quality) ? ` · quality ${fmt(r.quality, 3)} ${r.quality_unit || ""}` : "");
  const why = document.createElement("div");
  why.className = "small";
  why.textContent = (r.accepted ? "" : "reason: ") + (r.reason || "") +
    (r.saved_version ? ` — stored as calibration v${r.saved_version}` :
      (r.accepted ? ` — not stored${r.not_saved ? `: ${r.not_saved}` : ""}`
        : " — the active calibration is unchanged"));
  el.append(head, body, why);
}

// on real hardware these move the robot (a survey, a table watch, the white-noise
// identification): the operator says the workspace is clear first
const ROBOT_MOVES = {
  "offset": "visits a few poses around park",
  "optical-axis": "moves forward from four poses around park",
  "table-height": "parks low for the watch",
  "delay-markers": "sweeps across the middle of the workspace",
  "reference-survey": "sweeps across the middle of the workspace",
  "identification": "moves with white noise about park",
};

//: the procedures that move the robot live on the simulated rig too (the marker sweeps)
const LIVE_EVERYWHERE = new Set(["delay-markers", "reference-survey"]);

function confirmRobotMoves(what) {
  // declined: the Calibration card's message says so
  if (state.simulatedRig === true) return true;  // null: not known yet, so ask
  if (window.confirm(`${what}: the robot ${ROBOT_MOVES[what]}. ` +
    "Is its workspace clear of people and things?")) return true;
  $("calib-msg").textContent = `${what}: not started (the workspace was not confirmed clear)`;
  return false;
}

async function runProcedure(name) {
  const bar = $("progress");
  const msg = $("calib-msg");
  if (name in ROBOT_MOVES && !confirmRobotMoves(name)) return;
  bar.removeAttribute("value");  // indeterminate while the procedure runs
  bar.classList.remove("hidden");
  msg.textContent = `${name}: running…`;
  for (const b of $("wizard").querySelectorAll("button")) b.disabled = true;
  // the robot moves for these on real hardware (a survey, a table watch), and for the marker
  // sweeps on any rig (they run on the rig as it is): they can be ended, and are followed
  const moves = name in ROBOT_MOVES && (!state.simulatedRig || LIVE_EVERYWHERE.has(name));
  $("calib-stop").classList.toggle("hidden", !moves);
  let finished = false;
  const follow = moves ? setInterval(async () => {  // the loop's survey or watch under way
    try {
      const run = (await api("GET", "/api/procedures", undefined, false)).running;
      if (run && !finished) showRunning(run, name);  // (not an answer after the procedure's)
    } catch (e) {
      if (!finished) msg.textContent = `${name}: status unknown, retrying… (${e.message})`;
    }
  }, 1000) : null;
  let lost = null;  // why no answer came (the network): the procedure may still run
  try {
    const body = { save: $("calib-save").checked };
    if (name === "image-distance") {
      body.length_m = Number($("bar-length").value);
      body.distance_m = Number($("bar-distance").value);
    } else if (name === "distortion") {
      body.pattern = $("board-pattern").value;
      body.square_m = Number($("board-square").value);
    } else if (name === "offset" && !state.simulatedRig) {
      // the robot visits a few poses around park while the camera measures the ball
      body.ball_xyz_m = ["x", "y", "z"].map((k) => Number($(`offset-ball-${k}`).value));
    } else if (name === "table-height" && !state.simulatedRig) {
      // the robot parks low and the camera watches the served balls' bounces
      body.duration_s = Number($("watch-duration").value);
    }
    const r = await api("POST", `/api/procedures/${name}`, body);
    // (a procedure that moved the robot leaves it idle: say so, or the mode seems lost)
    msg.textContent = `${name}: ${r.accepted ? "accepted" : "refused"}` +
      (moves ? " — the robot is idle now: pick a mode to play again" : "");
    showCalibResult(name, r);
  } catch (e) {
    msg.textContent = `${name}: ${e.message}`;
    if (e.status === undefined) lost = e.message;
  }
  finished = true;
  if (follow !== null) clearInterval(follow);
  if (lost !== null) {  // followed until a successful look says nothing runs any more
    msg.textContent = `${name}: no answer (${lost}); status unknown, retrying…`;
    await untilNoProcedureRuns(name, null);
    msg.textContent = `${name}: ended, its answer lost on the way (a stored result is in ` +
      "the versions list)";
  }
  for (const b of $("wizard").querySelectorAll("button")) b.disabled = !b.dataset.usable;
  $("calib-stop").classList.add("hidden");
  bar.classList.add("hidden");
  bar.value = 0;
  refreshCalibration();
}

// The distortion from checkerboard views: each capture keeps the camera's newest image if
// the whole board is found in it (the operator moves and tilts the board between them).
async function captureBoardView() {
  const msg = $("calib-msg");
  try {
    const r = await api("POST", "/api/procedures/distortion/views",
      { pattern: $("board-pattern").value });
    $("board-views").textContent = String(r.views);
    msg.textContent = r.added ? `board view ${r.views} kept` : `board view not kept: ${r.reason}`;
  } catch (e) { msg.textContent = `board view: ${e.message}`; }
}

// ------------------------------------------------------------------ colour from clicks
// The first "click ball" / "click background" freezes a still of the camera's image in the
// preview (GET /api/frame.png); the operator clicks ball and background pixels on it and the
// server trains the colour table on that very image (its X-Frame-Id; any rig, a real camera
// too). "clear" and training return to the live preview.
const clicks = { mode: null, ball: [], background: [], frameId: null, stillUrl: null };

async function freezeStill() {
  const msg = $("calib-msg");
  msg.textContent = "colour: taking a still of the camera's image…";
  let r;
  try { r = await fetch("/api/frame.png", { cache: "no-store" }); }
  catch (e) { msg.textContent = `colour: no still (${e.message})`; return false; }
  if (!r.ok) {
    let why = `HTTP ${r.status}`;
    try { why = (await r.json()).detail || why; } catch (_) { /* not JSON */ }
    msg.textContent = `colour: no still: ${why}`;
    return false;
  }
  clicks.frameId = r.headers.get("X-Frame-Id");
  clicks.stillUrl = URL.createObjectURL(await r.blob());
  $("preview").src = clicks.stillUrl;
  msg.textContent = "colour: the preview is a still now: click on it (clear: back to live)";
  return true;
}

function unfreezeStill() {
  if (clicks.stillUrl) URL.revokeObjectURL(clicks.stillUrl);
  clicks.frameId = null;
  clicks.stillUrl = null;
  clicks.mode = null;
  reloadPreview();
}

async function pickClickMode(kind) {
  if (clicks.mode === kind) { clicks.mode = null; showClicks(); return; }
  if (!clicks.frameId && !(await freezeStill())) return;
  clicks.mode = kind;
  showClicks();
}

function showClicks() {
  $("click-count").textContent = `ball ${clicks.ball.length} · background ${clicks.background.length}`;
  for (const k of ["ball", "background"]) {
    $(`click-${k}`).classList.toggle("active", clicks.mode === k);
  }
  $("preview").style.cursor = clicks.mode ? "crosshair" : "";
}

function previewClick(e) {
  if (!clicks.mode) return;
  const img = e.currentTarget;
  if (!img.naturalWidth) return;
  // object-fit: contain -- the picture's own rectangle inside the element
  const s = Math.min(img.clientWidth / img.naturalWidth, img.clientHeight / img.naturalHeight);
  const col = (e.offsetX - (img.clientWidth - img.naturalWidth * s) / 2) / s;
  const row = (e.offsetY - (img.clientHeight - img.naturalHeight * s) / 2) / s;
  if (col < 0 || row < 0 || col >= img.naturalWidth || row >= img.naturalHeight) return;
  clicks[clicks.mode].push([col, row]);
  showClicks();
}

async function trainColour() {
  const msg = $("calib-msg");
  if (!clicks.ball.length || !clicks.background.length) {
    msg.textContent = "colour: click the ball and the background in the preview first";
    return;
  }
  msg.textContent = "colour: training on the still clicked on…";
  const body = { ball: clicks.ball, background: clicks.background, save: $("calib-save").checked };
  if (clicks.frameId) body.frame_id = clicks.frameId;
  try {
    const r = await api("POST", "/api/procedures/colour", body);
    msg.textContent = `colour: ${r.accepted ? "accepted" : "refused"}`;
    showCalibResult("colour", r);
    if (r.accepted) {  // refused: the still and its clicks stay, to add to or clear
      clicks.ball = []; clicks.background = [];
      unfreezeStill();
      showClicks();
    }
  } catch (e) {
    msg.textContent = `colour: ${e.message}`;
  }
  refreshCalibration();
}

async function startIdentification() {
  // true once the server has started the run (on real hardware the operator confirms first)
  const msg = $("calib-msg");
  if (!confirmRobotMoves("identification")) return false;
  const body = { duration_s: Number($("ident-duration").value), axes: $("ident-axes").value };
  try { await api("POST", "/api/identify", body); }
  catch (e) { msg.textContent = `identification: ${e.message}`; return false; }
  return true;
}

async function runIdentification() {
  if (await startIdentification()) await followIdentification();
}

async function followIdentification() {
  // progress until the run ends, then its results (a run started before a reload, or in
  // another tab, too)
  if (state.followingIdent) return;
  state.followingIdent = true;
  try { await followRun(); } finally { state.followingIdent = false; }
}

async function followRun() {
  const bar = $("progress");
  const msg = $("calib-msg");
  bar.value = 0;
  bar.classList.remove("hidden");
  $("identify").disabled = true;
  let job = null;
  for (;;) {
    await new Promise((r) => setTimeout(r, 500));
    try { job = await api("GET", "/api/identify", undefined, false); }
    catch (e) {  // proves nothing: the run may go on; asked again
      msg.textContent = `identification: status unknown, retrying… (${e.message})`;
      await new Promise((r) => setTimeout(r, 500));
      continue;
    }
    bar.value = job.progress ?? 0;
    const done = job.state === "running" && (job.progress ?? 0) >= 0.999;
    msg.textContent = done ? "identification: recorded; analysing the spectra…"
      : `identification: ${job.state} ${(100 * (job.progress ?? 0)).toFixed(0)} %` +
        (job.error ? ` — ${job.error}` : "");
    if (job.state !== "running") break;
  }
  bar.classList.add("hidden");
  $("identify").disabled = false;
  if (job && (job.state === "done" || job.state === "stopped")) {
    $("ident-summary").textContent = job.summary || "";
    await loadIdentification();
  }
}

// ------------------------------------------------------------------ identification results
const SYSTEMS = ["H_robot", "H_camera", "H_tot", "S"];
const ident = { report: null, bode: new Map(), key: null, hoverI: null };

async function loadIdentification() {
  try { ident.report = await api("GET", "/api/identify/report", undefined, false); }
  catch (e) { flash(`identification report: ${e.message}`); return; }
  ident.bode.clear();
  const sel = $("bode-select");
  sel.innerHTML = "";
  for (const axis of Object.keys(ident.report.axes)) {
    for (const sys of SYSTEMS) {
      try {
        ident.bode.set(`${axis}/${sys}`, await api("GET", `/api/identify/bode/${axis}/${sys}`,
          undefined, false));
      } catch (e) { continue; }
      const o = document.createElement("option");
      o.value = `${axis}/${sys}`;
      o.textContent = `${axis.toUpperCase()} axis · ${sys}`;
      sel.appendChild(o);
    }
  }
  $("ident-results").classList.remove("hidden");
  $("ident-hint").classList.add("hidden");
  showIdentNumbers(ident.report);
  showProposals(ident.report.proposals || {}, ident.report.withheld || {});
  if (sel.options.length) { sel.value = sel.options[0].value; selectBode(sel.value); }
}

// after a robot model change: the model numbers and curves again (the measured data and
// the proposals stay as they are)
async function refreshModelCurves() {
  if (!ident.report) return;
  try { ident.report = await api("GET", "/api/identify/report", undefined, false); }
  catch (_) { return; }
  for (const key of [...ident.bode.keys()]) {
    try { ident.bode.set(key, await api("GET", `/api/identify/bode/${key}`, undefined, false)); }
    catch (_) { /* keep the previous curves */ }
  }
  showIdentNumbers(ident.report);
  drawBode();
}

function selectBode(key) {
  ident.key = key;
  ident.hoverI = null;
  $("bode-readout").textContent = "hover a plot for the values";
  drawBode();
}

const ms = (s) => (s === null || s === undefined ? "–" : `${(1000 * s).toFixed(1)} ms`);

function showIdentNumbers(rep) {
  const rows = [];
  for (const [ax, n] of Object.entries(rep.axes)) {
    const mod = (rep.model || {})[ax] || {};
    const hr = n.H_robot || {}; const hc = n.H_camera || {}; const res = n.rod_resonance || {};
    const mr = mod.H_robot || {};
    const marg = (m) => (!m || m.error ? (m ? m.error : "–")
      : `PM ${fmt(m.phase_margin_deg, 1)}°, GM ${fmt(m.gain_margin_db, 1)} dB, ` +
        `modulus ${fmt(m.modulus_margin, 2)}, crossover ${fmt(m.crossover_hz, 2)} Hz`);
    const fit = (f) => (!f ? "–" : f.degenerate ? "not second order"
      : `ωn ${fmt(f.wn_hz, 2)} Hz, ζ ${fmt(f.zeta, 2)}, delay ${ms(f.delay_s)}`);
    rows.push([textEl("b", ax.toUpperCase()), ""]);
    rows.push(["H_robot", `ωn ${fmt(hr.wn_hz, 2)} Hz, ζ ${fmt(hr.zeta, 2)}, delay ${ms(hr.delay_s)}` +
      ` (model ${fmt(mr.wn_hz, 2)} Hz, ${fmt(mr.zeta, 2)}, ${ms(mr.delay_s)})`]);
    rows.push(["H_camera", `ωn ${fmt(hc.wn_hz, 2)} Hz, ζ ${fmt(hc.zeta, 2)}, delay ${ms(hc.delay_s)}`]);
    rows.push(["camera-path delay", `${ms(n.camera_path_delay_s)} (model ${ms(mod.camera_path_delay_s)})`]);
    rows.push(["camera-robot delay", ms(n.camera_robot_delay_s)]);
    rows.push(["rod resonance", res.f_hz !== undefined
      ? `${fmt(res.f_hz, 2)} Hz, ${fmt(res.peak_db, 1)} dB, Q ${fmt(res.q_factor, 1)}` +
        ` (model ${fmt(mod.rod_resonance_hz, 2)} Hz)` : (res.error || "–")]);
    const tl = n.tracking_loop || {}; const rl = n.robot_loop || {};
    rows.push(["tracking loop", `${fit(tl.fit)}; ${marg(tl.margins)}`]);
    rows.push(["robot PID loop", `${fit(rl.fit)}; ${marg(rl.margins)}`]);
    const coh = n.coherence || {};
    rows.push(["coherence min / mean", Object.entries(coh).map(([k, v]) =>
      `${k === "u" ? "γ²wu (seed Fig. 27)" : k} ${fmt(v.band_hz[0], 2)}–${fmt(v.band_hz[1], 0)} Hz: ` +
      `${fmt(v.min, 2)} / ${fmt(v.mean, 2)}`).join("; ")]);
  }
  fillTable($("ident-numbers"), rows);
}

// proposal keys without a config field of their own (shown, not applied)
const INFO_ONLY = new Set(["predictor.camera_robot_delay_intervals"]);

// prop: key -> proposed value; withheld: key -> why it is not proposed (shown, no checkbox)
function showProposals(prop, withheld = {}) {
  const box = $("ident-proposals");
  const rows = [];
  for (const [k, v] of Object.entries(prop)) {
    const val = typeof v === "number" && !Number.isInteger(v) ? v.toPrecision(4) : String(v);
    let pick = "";
    if (!INFO_ONLY.has(k)) {
      pick = document.createElement("input");
      pick.type = "checkbox";
      pick.checked = true;
      pick.dataset.key = k;
      pick.setAttribute("aria-label", `apply ${k}`);
    }
    rows.push([pick, k, INFO_ONLY.has(k) ? `${val} (information)` : val]);
  }
  for (const [k, why] of Object.entries(withheld)) rows.push(["", k, `not proposed: ${why}`]);
  fillTable(box, rows);
  $("apply-proposals").disabled = !box.querySelector("input[data-key]");
  $("apply-msg").textContent = "";
}

async function applyProposals() {
  const keys = [...$("ident-proposals").querySelectorAll("input[data-key]:checked")]
    .map((el) => el.dataset.key);
  $("apply-msg").textContent = "";
  if (!keys.length) { $("apply-msg").textContent = "nothing selected"; return; }
  $("apply-proposals").disabled = true;
  $("apply-msg").dataset.state = "busy";
  try {
    const r = await api("POST", "/api/identify/apply", { keys, report: ident.report?.id });
    const txt = Object.entries(r.config).map(([k, v]) => `${k} = ${fmt(v, 4)}`).join(", ");
    const rm = r.robot_model ? `; robot model v${r.robot_model.active.version} active` : "";
    $("apply-msg").textContent = `applied: ${txt}${rm}`;
    $("apply-msg").dataset.state = "applied";
    flash(r.robot_model ? `robot model v${r.robot_model.active.version} active`
      : "identification proposals applied", false);
    if (r.robot_model) await refreshModelCurves();
  } catch (e) {
    $("apply-msg").textContent = `not applied (the previous configuration stays): ${e.message}`;
    $("apply-msg").dataset.state = "refused";
  }
  $("apply-proposals").disabled = false;
  refreshRobotModel();
}

// robot model versions (the product's belief: identified plants the operator applied; a
// switch is taken by the running loop and never changes the robot itself)
async function switchRobotModel(path, what) {
  $("robot-msg").textContent = `${what} …`;
  try {
    const r = await api("POST", path);
    $("robot-msg").textContent = `robot model v${r.active.version} active`;
    flash(`robot model v${r.active.version} active`, false);
    await refreshModelCurves();
  } catch (e) {
    $("robot-msg").textContent = `${what} failed (the previous configuration stays): ${e.message}`;
  }
  refreshRobotModel();
}

async function refreshRobotModel() {
  let m;
  try { m = await api("GET", "/api/robot-model", undefined, false); } catch (_) { return; }
  const rb = m.active;
  renderVersions($("robot-versions"), m.versions,
    (v) => (v.active && rb ? `: ωn ${fmt(rb.plant_wn_hz, 3)} Hz, ζ ${fmt(rb.plant_zeta, 3)}, ` +
      `delay ${ms(rb.plant_delay_s)}` : ""),
    (v) => switchRobotModel(`/api/robot-model/activate/${v.version}`, `activate v${v.version}`));
}

// log-frequency axis helpers; plot area inside margins
const PAD = { l: 46, r: 10, t: 16, b: 22 };

function bodeFrame(c, fmin, fmax, ymin, ymax, label, ticks) {
  const ctx = c.getContext("2d"); const w = c.width; const h = c.height;
  ctx.clearRect(0, 0, w, h);
  const lx0 = Math.log10(fmin); const lx1 = Math.log10(fmax);
  const X = (f) => PAD.l + (w - PAD.l - PAD.r) * (Math.log10(f) - lx0) / (lx1 - lx0);
  const Y = (v) => PAD.t + (h - PAD.t - PAD.b) * (ymax - v) / (ymax - ymin);
  ctx.font = "10px sans-serif"; ctx.lineWidth = 1;
  for (let d = Math.floor(lx0); d <= Math.ceil(lx1); d++) {  // decades + 2, 5
    for (const m of [1, 2, 5]) {
      const f = m * 10 ** d;
      if (f < fmin || f > fmax) continue;
      ctx.strokeStyle = m === 1 ? "#3a424c" : "#262c34";
      ctx.beginPath(); ctx.moveTo(X(f), PAD.t); ctx.lineTo(X(f), h - PAD.b); ctx.stroke();
      ctx.fillStyle = "#9aa4ad"; ctx.fillText(`${f}`, X(f) - 6, h - 8);
    }
  }
  for (const v of ticks) {
    ctx.strokeStyle = "#262c34";
    ctx.beginPath(); ctx.moveTo(PAD.l, Y(v)); ctx.lineTo(w - PAD.r, Y(v)); ctx.stroke();
    ctx.fillStyle = "#9aa4ad"; ctx.fillText(`${+v.toFixed(2)}`, 2, Y(v) + 3);
  }
  ctx.fillStyle = "#c9d1d9"; ctx.fillText(label, PAD.l + 4, 11);
  ctx.fillText("Hz", w - PAD.r - 14, h - 8);
  ctx.strokeStyle = "#555"; ctx.strokeRect(PAD.l, PAD.t, w - PAD.l - PAD.r, h - PAD.t - PAD.b);
  return { ctx, X, Y };
}

function niceTicks(lo, hi, n = 5) {
  const step0 = (hi - lo) / n;
  const mag = 10 ** Math.floor(Math.log10(step0));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= step0) || step0;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + 1e-9; v += step) out.push(v);
  return out;
}

function drawCurve(p, f, y, color, dash = []) {
  const { ctx, X, Y } = p;
  ctx.strokeStyle = color; ctx.setLineDash(dash); ctx.lineWidth = 1.5;
  ctx.beginPath();
  let n = 0; let pen = false;
  for (let i = 0; i < f.length; i++) {
    if (!(f[i] > 0) || y[i] === null || !Number.isFinite(y[i])) { pen = false; continue; }
    if (pen) ctx.lineTo(X(f[i]), Y(y[i])); else ctx.moveTo(X(f[i]), Y(y[i]));
    pen = true; n++;
  }
  ctx.stroke(); ctx.setLineDash([]); ctx.lineWidth = 1;
  return n;
}

function range(arrays, pad) {
  let lo = Infinity; let hi = -Infinity;
  for (const a of arrays) for (const v of a) if (v !== null && Number.isFinite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  if (!Number.isFinite(lo)) return [-1, 1];
  if (hi - lo < 1e-6) { lo -= 1; hi += 1; }
  return [lo - pad * (hi - lo), hi + pad * (hi - lo)];
}

const COLORS = { meas: "#58a6ff", fit: "#f0883e", model: "#8b949e" };

function drawBode() {
  const b = ident.bode.get(ident.key);
  if (!b) return;
  const f = b.f_hz;
  const pos = f.filter((v) => v > 0);
  const fmin = pos[0]; const fmax = pos[pos.length - 1];
  const panels = [
    ["bode-mag", "magnitude (dB)", "magnitude_db"],
    ["bode-phase", "phase (deg)", "phase_deg"],
  ];
  let points = 0;
  for (const [id, label, key] of panels) {
    const series = [b[key]];
    if (b.fit) series.push(b.fit[key]);
    if (b.model) series.push(b.model[key]);
    const [lo, hi] = key === "magnitude_db" ? range(series, 0.08) : range([b[key]], 0.08);
    const p = bodeFrame($(id), fmin, fmax, lo, hi, label, niceTicks(lo, hi));
    if (b.model) drawCurve(p, f, b.model[key], COLORS.model, [5, 4]);
    if (b.fit) drawCurve(p, f, b.fit[key], COLORS.fit, [2, 2]);
    const n = drawCurve(p, f, b[key], COLORS.meas);
    $(id).dataset.points = n;
    points = Math.max(points, n);
    hoverLine(p, f, $(id));
  }
  const pc = bodeFrame($("bode-coh"), fmin, fmax, 0, 1.05, "coherence", [0, 0.5, 0.9]);
  $("bode-coh").dataset.points = drawCurve(pc, f, b.coherence, COLORS.meas);
  hoverLine(pc, f, $("bode-coh"));
  const box = $("bode");
  box.dataset.drawn = ident.key;
  box.dataset.points = points;
  $("bode-legend").innerHTML =
    `<span style="color:${COLORS.meas}">━ measured</span> ` +
    (b.fit ? `<span style="color:${COLORS.fit}">┅ fitted (ωn ${fmt(b.fit.params.wn_hz, 2)} Hz, ` +
      `ζ ${fmt(b.fit.params.zeta, 2)}, delay ${ms(b.fit.params.delay_s)})</span> ` : "") +
    (b.model ? `<span style="color:${COLORS.model}">╌ robot model v${b.model.version}</span>` : "");
}

function hoverLine(p, f, c) {
  const i = ident.hoverI;
  if (i === null || !(f[i] > 0)) return;
  const { ctx, X } = p;
  ctx.strokeStyle = "#e6e6e6"; ctx.setLineDash([3, 3]);
  ctx.beginPath(); ctx.moveTo(X(f[i]), PAD.t); ctx.lineTo(X(f[i]), c.height - PAD.b); ctx.stroke();
  ctx.setLineDash([]);
}

function onBodeHover(ev) {
  const b = ident.bode.get(ident.key);
  if (!b) return;
  const c = ev.currentTarget;
  const x = ev.offsetX * c.width / c.clientWidth;  // CSS pixels -> canvas pixels
  const f = b.f_hz;
  const pos = f.filter((v) => v > 0);
  const lx0 = Math.log10(pos[0]); const lx1 = Math.log10(pos[pos.length - 1]);
  const fx = 10 ** (lx0 + (lx1 - lx0) * (x - PAD.l) / (c.width - PAD.l - PAD.r));
  let best = null;
  for (let i = 0; i < f.length; i++) {
    if (f[i] > 0 && (best === null || Math.abs(Math.log(f[i] / fx)) < Math.abs(Math.log(f[best] / fx)))) best = i;
  }
  ident.hoverI = best;
  const v = (a) => (a ? fmt(a[best], 2) : "–");
  $("bode-readout").textContent = `f = ${fmt(f[best], 3)} Hz · |${b.system}| = ${v(b.magnitude_db)} dB` +
    (b.fit ? ` (fit ${v(b.fit.magnitude_db)})` : "") + (b.model ? ` (model ${v(b.model.magnitude_db)})` : "") +
    ` · phase ${v(b.phase_deg)}°` + (b.fit ? ` (fit ${v(b.fit.phase_deg)})` : "") +
    ` · coherence ${v(b.coherence)}`;
  drawBode();
}

// ------------------------------------------------------------------ plots
function axes(ctx, w, h, label) {
  ctx.clearRect(0, 0, w, h);
  ctx.strokeStyle = "#333"; ctx.beginPath(); ctx.moveTo(30, 5); ctx.lineTo(30, h - 15);
  ctx.lineTo(w - 5, h - 15); ctx.stroke();
  ctx.fillStyle = "#9aa4ad"; ctx.font = "10px sans-serif"; ctx.fillText(label, 34, 12);
}

function drawHits() {
  const c = $("plot-hits"); const ctx = c.getContext("2d"); const w = c.width; const h = c.height;
  const N = (state.status && state.status.hits && state.status.hits.window) || 20;
  const mode = state.status && state.status.hits && state.status.hits.mode;
  axes(ctx, w, h, `rolling hit rate over ${N} reachable balls${mode ? ` (${mode})` : ""}`);
  // as the rate above: the reachable balls of the mode it is for
  const hist = state.hitHistory.filter((e) => e.reachable !== false && (!mode || e.mode === mode));
  if (!hist.length) return;
  const pts = hist.map((_, i) => {
    const win = hist.slice(Math.max(0, i - N + 1), i + 1);
    return win.filter((e) => e.hit).length / win.length;
  });
  ctx.strokeStyle = "#2ea043"; ctx.beginPath();
  pts.forEach((v, i) => {
    const x = 30 + (w - 40) * (pts.length === 1 ? 1 : i / (pts.length - 1));
    const y = (h - 15) - (h - 25) * v;
    if (i) ctx.lineTo(x, y); else ctx.moveTo(x, y);
  });
  ctx.stroke();
  ctx.fillStyle = "#9aa4ad"; ctx.fillText("100%", 2, 14); ctx.fillText("0", 18, h - 16);
}

function drawErr() {
  const c = $("plot-err"); const ctx = c.getContext("2d"); const w = c.width; const h = c.height;
  axes(ctx, w, h, "|impact − final estimate| (m) vs time to impact (s)");
  const tmax = 1.0; const emax = 0.3;
  ctx.fillStyle = "#2f81f7";
  for (const p of state.errPoints) {
    if (p.tti < 0 || p.tti > tmax) continue;
    const x = 30 + (w - 40) * (1 - p.tti / tmax);
    const y = (h - 15) - (h - 25) * Math.min(p.err / emax, 1);
    ctx.fillRect(x - 1, y - 1, 3, 3);
  }
  ctx.fillStyle = "#9aa4ad"; ctx.fillText(`${emax}`, 2, 14); ctx.fillText("1 s", 30, h - 3);
  ctx.fillText("0", w - 12, h - 3);
}

// ------------------------------------------------------------------ start
async function pollStatus() {
  try { onStatus(await api("GET", "/api/status", undefined, false)); } catch (_) { /* retry */ }
}

window.addEventListener("load", async () => {
  initToken();  // (the E-STOP button is wired already: see the top of this file)
  $("reset").onclick = resetFault;
  $("config-reset").onclick = resetConfig;
  $("rollback").onclick = async () => {
    try { await api("POST", "/api/calibration/rollback"); flash("calibration rolled back", false); }
    catch (e) { flash(`roll back: ${e.message}`); }
    refreshCalibration();
  };
  $("identify").onclick = runIdentification;
  $("calib-stop").onclick = async () => {
    try { await api("POST", "/api/procedures/stop", {}); }
    catch (e) { $("calib-msg").textContent = `stop: ${e.message}`; }
  };
  for (const k of ["ball", "background"]) {
    $(`click-${k}`).onclick = () => pickClickMode(k);
  }
  $("click-clear").onclick = () => {
    clicks.ball = []; clicks.background = []; unfreezeStill(); showClicks();
  };
  $("click-train").onclick = trainColour;
  $("board-capture").onclick = captureBoardView;
  $("board-clear").onclick = async () => {
    try { await api("DELETE", "/api/procedures/distortion/views"); $("board-views").textContent = "0"; }
    catch (e) { $("calib-msg").textContent = `board views: ${e.message}`; }
  };
  $("preview").addEventListener("click", previewClick);
  $("bode-select").onchange = (e) => selectBode(e.target.value);
  for (const id of ["bode-mag", "bode-phase", "bode-coh"]) $(id).addEventListener("mousemove", onBodeHover);
  $("apply-proposals").onclick = applyProposals;
  $("robot-rollback").onclick = () => switchRobotModel("/api/robot-model/rollback", "roll back");
  $("identify-stop").onclick = async () => {
    try { await api("POST", "/api/identify/stop"); } catch (e) { flash(`stop: ${e.message}`); }
  };
  connect();
  drawHits(); drawErr();
  await pollStatus();
  try { await initModes(); await initSliders(); } catch (e) { flash(e.message); }
  refreshCalibration();  // (the robot model versions with it)
  initWizard();
  try {  // a finished identification (e.g. before a reload) is shown again
    const job = await api("GET", "/api/identify", undefined, false);
    if (job.state === "done" || job.state === "stopped") {
      $("ident-summary").textContent = job.summary || "";
      loadIdentification();
    } else if (job.state === "running") {
      followIdentification();
    }
  } catch (_) { /* none */ }
  // a loop that stopped sending (stalled, paused) or a server gone must not look live
  setInterval(showTelemetryGap, 1000);
  setInterval(async () => {  // the status feed stalled on a live socket: ask for it
    const last = state.lastStatusMs;
    if (last === undefined || !state.ws || state.ws.readyState !== WebSocket.OPEN
        || performance.now() - last < STATUS_STALE_MS) return;
    try { onStatus(await api("GET", "/api/status", undefined, false)); } catch (_) { /* next */ }
  }, 1000);
  setInterval(refreshSliders, 10000);
  // versions saved or activated from another tab, the API or the command line
  setInterval(refreshCalibration, 15000);  // (it refreshes the robot models too)
  setInterval(async () => {  // a run started in another tab is followed here too
    if (state.followingIdent) return;
    try {
      const job = await api("GET", "/api/identify", undefined, false);
      if (job.state === "running") followIdentification();
    } catch (_) { /* the next check */ }
  }, 5000);
  // the MJPEG stream reconnects if the loop restarted
  $("preview").onerror = () => setTimeout(reloadPreview, 1000);
});
