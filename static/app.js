// pongbot operator page: plain JS, no build step.
// Watching needs nothing; changes send the operator token (X-Operator-Token). The token is
// taken from the URL fragment (#token=...) that `pongbot serve` prints, or typed in.
"use strict";

const $ = (id) => document.getElementById(id);
const state = {
  token: "", ws: null, wsBackoff: 500, frames: [], status: null, mode: null,
  hitHistory: [],          // [{hit: bool}], newest last
  traces: new Map(),       // trace_id -> [{t, x, z, ti}]
  errPoints: [],           // [{tti, err}]
  sliders: {},
};

// ------------------------------------------------------------------ token
function initToken() {
  const m = location.hash.match(/token=([^&]+)/);
  if (m) {
    localStorage.setItem("pongbot-token", decodeURIComponent(m[1]));
    history.replaceState(null, "", location.pathname);
  }
  state.token = localStorage.getItem("pongbot-token") || "";
  $("token").value = state.token;
  $("token").addEventListener("change", (e) => {
    state.token = e.target.value.trim();
    localStorage.setItem("pongbot-token", state.token);
  });
}

// ------------------------------------------------------------------ http
async function api(method, path, body, needToken = true) {
  const headers = { "Content-Type": "application/json" };
  if (needToken && state.token) headers["X-Operator-Token"] = state.token;
  const res = await fetch(path, {
    method, headers, body: body === undefined ? undefined : JSON.stringify(body),
  });
  let data = null;
  try { data = await res.json(); } catch (_) { /* empty body */ }
  if (!res.ok) {
    const detail = data && data.detail ? data.detail : res.statusText;
    throw new Error(`${res.status}: ${typeof detail === "string" ? detail : JSON.stringify(detail)}`);
  }
  return data;
}

function flash(text, isError = true) {
  const el = $("msg");
  el.textContent = text;
  el.classList.toggle("hidden", !text);
  el.style.background = isError ? "#5a2a17" : "#1f4d2c";
  clearTimeout(flash.t);
  flash.t = setTimeout(() => el.classList.add("hidden"), 6000);
}

// ------------------------------------------------------------------ websocket
function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/ws/telemetry`);
  state.ws = ws;
  ws.onopen = () => { state.wsBackoff = 500; setPill("conn", "live", true); };
  ws.onclose = () => {
    setPill("conn", "disconnected", false);
    setTimeout(connect, state.wsBackoff);
    state.wsBackoff = Math.min(state.wsBackoff * 2, 8000);
  };
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type === "telemetry") onTelemetry(msg.data);
    else if (msg.type === "hit") onHit(msg.data);
    else if (msg.type === "appliance") onStatus(msg.data);
  };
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
  $("fps").textContent = `${state.frames.length} Hz telemetry · frame ${t.seq}`;
  $("fps").dataset.seq = t.seq;
  if (t.mode !== state.mode) setModeUi(t.mode);
  $("ball").textContent = t.ball_xyz_robot
    ? `ball (${t.ball_xyz_robot.map((v) => fmt(v)).join(", ")}) m` : "no ball";
  if (t.impact) {
    $("impact").textContent =
      `impact x=${fmt(t.impact.x_m)} z=${fmt(t.impact.z_m)} in ${fmt((t.impact.t_s - t.t_s) * 1000, 0)} ms`;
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
  const p = s.process;
  setPill("proc", `loop: ${p.state}${p.restarts ? ` (restarts ${p.restarts})` : ""}`,
    p.state === "running");
  const loop = s.loop || {};
  // the banner: what is wrong *now*; recent loop messages go to the small line below it
  const faults = [];
  if (s.estop_latched) faults.push("EMERGENCY STOP active");
  if (p.state !== "running" && p.state !== "starting") faults.push(`loop ${p.state}`);
  if (s.fault) faults.push(s.fault);
  if (loop.camera_state && loop.camera_state !== "ok") faults.push(`camera ${loop.camera_state}`);
  if (loop.can_state && !["ok", "unknown"].includes(loop.can_state)) faults.push(`CAN ${loop.can_state}`);
  if (["fault", "estop"].includes(loop.robot_status) && !s.estop_latched) {
    faults.push(`robot ${loop.robot_status}`);
  }
  if (faults.length) showFault(faults.join(" · ")); else hideFault();
  $("recent-faults").textContent = (loop.faults || []).length
    ? `recent loop messages: ${loop.faults.slice(-3).join(" · ")}` : "";
  if (s.mode !== state.mode) setModeUi(s.mode);
  const h = s.hits || {};
  $("hits").textContent = h.hits ?? 0;
  $("balls").textContent = h.balls ?? 0;
  $("win").textContent = h.window ?? 20;
  $("hitrate").textContent = h.hit_rate === null || h.hit_rate === undefined
    ? "–" : `${(100 * h.hit_rate).toFixed(0)} %`;
  $("hitrate-win").textContent = h.hit_rate_window === null || h.hit_rate_window === undefined
    ? "–" : `${(100 * h.hit_rate_window).toFixed(0)} %`;
  $("calib-version").textContent = s.calibration_version;
  const rows = [["fps", fmt(loop.fps, 1)], ["overruns", loop.overruns ?? "–"],
    ["e2e latency ms", fmt(loop.e2e_latency_ms, 1)], ["camera", loop.camera_state ?? "–"],
    ["CAN", loop.can_state ?? "–"], ["robot", loop.robot_status ?? "–"],
    ["dropped telemetry", s.channel ? s.channel.loop_dropped : "–"]];
  for (const [name, st] of Object.entries(loop.stages || {})) {
    rows.push([`${name} ms (mean/p95/worst)`, `${fmt(st.mean_ms)} / ${fmt(st.p95_ms)} / ${fmt(st.worst_ms)}`]);
  }
  $("stages").innerHTML = rows.map(([a, b]) => `<tr><td>${a}</td><td>${b}</td></tr>`).join("");
  const frame = $("scene");
  if (s.viser_port && !frame.src) {
    frame.src = `${location.protocol}//${location.hostname}:${s.viser_port}/`;
  }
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
    b.onclick = async () => {
      try {
        const r = await api("PUT", "/api/mode", { mode });
        setModeUi(r.mode);
      } catch (e) { flash(`mode ${mode}: ${e.message}`); }
    };
    box.appendChild(b);
  }
  setModeUi(m.mode);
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
    input.addEventListener("input", () => { out.textContent = isBool ? input.checked : input.value; });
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

async function estop() {
  try {
    const r = await api("POST", "/api/estop", undefined, false);
    showFault(`EMERGENCY STOP active — ${r.detail}`);
  } catch (e) { showFault(`EMERGENCY STOP requested; server said ${e.message}`); }
}

async function resetFault() {
  try {
    await api("POST", "/api/fault/reset");
    hideFault();
    flash("fault reset; robot idle", false);
  } catch (e) { flash(`reset: ${e.message}`); }
}

// ------------------------------------------------------------------ calibration
async function refreshCalibration() {
  try {
    const c = await api("GET", "/api/calibration", undefined, false);
    $("calib-version").textContent = c.active.version;
    $("calib-versions").innerHTML = c.versions.map((v) =>
      `<li>${v.active ? "<b>" : ""}v${v.version} — ${v.created}${v.active ? "</b>" : ""}</li>`).join("");
  } catch (e) { $("calib-msg").textContent = e.message; }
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
    b.title = p.calibrates;
    b.dataset.proc = p.name;
    b.onclick = () => runProcedure(p.name);
    box.appendChild(b);
  }
}

async function runProcedure(name) {
  const bar = $("progress");
  const msg = $("calib-msg");
  bar.removeAttribute("value");  // indeterminate while the procedure runs
  bar.classList.remove("hidden");
  msg.textContent = `${name}: running…`;
  try {
    const r = await api("POST", `/api/procedures/${name}`, { save: $("calib-save").checked });
    const val = Array.isArray(r.value) ? r.value.map((v) => fmt(v, 3)).join(", ") : fmt(r.value, 4);
    msg.textContent = `${name}: ${r.accepted ? "accepted" : "refused"} ${r.parameter ?? ""} = ${val}` +
      (r.saved_version ? ` — stored as v${r.saved_version}` : "") + (r.reason ? ` (${r.reason})` : "");
  } catch (e) {
    msg.textContent = `${name}: ${e.message}`;
  }
  bar.classList.add("hidden");
  bar.value = 0;
  refreshCalibration();
}

async function runIdentification() {
  const bar = $("progress");
  const msg = $("calib-msg");
  try { await api("POST", "/api/identify", {}); }
  catch (e) { msg.textContent = `identification: ${e.message}`; return; }
  bar.value = 0;
  bar.classList.remove("hidden");
  for (;;) {
    await new Promise((r) => setTimeout(r, 500));
    let job;
    try { job = await api("GET", "/api/identify", undefined, false); }
    catch (e) { msg.textContent = e.message; break; }
    bar.value = job.progress ?? 0;
    msg.textContent = `identification: ${job.state} ${(100 * (job.progress ?? 0)).toFixed(0)} %` +
      (job.error ? ` — ${job.error}` : "") + (job.summary ? ` — ${job.summary}` : "");
    if (job.state !== "running") break;
  }
  bar.classList.add("hidden");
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
  axes(ctx, w, h, `rolling hit rate over ${N} balls`);
  const hist = state.hitHistory;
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
  initToken();
  $("estop").onclick = estop;
  $("reset").onclick = resetFault;
  $("rollback").onclick = async () => {
    try { await api("POST", "/api/calibration/rollback"); flash("calibration rolled back", false); }
    catch (e) { flash(`roll back: ${e.message}`); }
    refreshCalibration();
  };
  $("identify").onclick = runIdentification;
  $("identify-stop").onclick = async () => {
    try { await api("POST", "/api/identify/stop"); } catch (e) { flash(`stop: ${e.message}`); }
  };
  connect();
  drawHits(); drawErr();
  await pollStatus();
  try { await initModes(); await initSliders(); } catch (e) { flash(e.message); }
  refreshCalibration();
  initWizard();
  // the MJPEG stream reconnects if the loop restarted
  $("preview").onerror = () => setTimeout(() => {
    $("preview").src = `/api/preview.mjpg?r=${Date.now()}`;
  }, 1000);
});
