// promptservo dashboard: plain JS, no libraries, nothing loaded from outside the gateway.
// REST calls send "Authorization: Bearer <key>"; the EventSource stream, which cannot set
// headers, passes the same key as ?token=. The key lives in this browser's localStorage; it
// comes from the form, or from the page's own address (/?token=KEY, e.g. printed by `up`).
"use strict";

const KEY_STORAGE = "promptservo.apiKey";
const ROBOT_STORAGE = "promptservo.robot";
const TERMINAL = new Set(["succeeded", "failed", "cancelled"]);
const ROBOTS_EVERY_MS = 3000;
const SERVICES_EVERY_MS = 5000;

const $ = (id) => document.getElementById(id);

const ui = {
  key: $("api-key"),
  robot: $("robot"),
  robotState: $("robot-state"),
  prompt: $("prompt"),
  grasp: $("grasp"),
  start: $("start"),
  cancel: $("cancel"),
  message: $("message"),
  services: $("services"),
  streamState: $("stream-state"),
  live: $("live"),
  frameInfo: $("frame-info"),
  taskState: $("task-state"),
  taskId: $("task-id"),
  taskPrompt: $("task-prompt"),
  taskReason: $("task-reason"),
  taskStep: $("task-step"),
  taskError: $("task-error"),
  plot: $("plot"),
};

const state = {
  key: localStorage.getItem(KEY_STORAGE) || "",
  robot: localStorage.getItem(ROBOT_STORAGE) || "",
  source: null,
  reopenTimer: null,
  task: null,
  busy: false, // the selected robot runs a task (from the stream's robot events)
  frame: null, // the last frame event and when it arrived (this browser's clock)
  frameAt: 0,
};

// A frame older than this with no task running means an idle robot: the simulator renders
// its camera only while it servos, so the picture is simply the last one, not a frozen camera.
const IDLE_AFTER_MS = 2000;

class ApiError extends Error {
  constructor(status, message) {
    super(message);
    this.status = status;
  }
}

function describeDetail(body, status) {
  const detail = body && body.detail;
  if (typeof detail === "string") return detail;
  if (Array.isArray(detail)) {
    return detail
      .map((e) => {
        const where = Array.isArray(e.loc) ? e.loc.filter((p) => p !== "body").join(".") : "";
        return where ? `${where}: ${e.msg}` : e.msg;
      })
      .join("; ");
  }
  return `HTTP ${status}`;
}

async function api(method, path, body) {
  const headers = { Accept: "application/json" };
  if (state.key) headers.Authorization = `Bearer ${state.key}`;
  const init = { method, headers };
  if (body !== undefined) {
    headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  const response = await fetch(path, init);
  let data = null;
  try {
    data = await response.json();
  } catch (_) {
    data = null;
  }
  if (!response.ok) {
    let text = describeDetail(data, response.status);
    if (response.status === 401) text = `API key missing or rejected (${text}): enter it above`;
    if (response.status === 429) text = `rate limited: ${text}`;
    throw new ApiError(response.status, text);
  }
  return data;
}

function say(text, kind) {
  ui.message.textContent = text;
  ui.message.className = `message ${kind || ""}`;
}

// ------------------------------------------------------------------------------- robots

function renderRobots(robots) {
  const previous = ui.robot.value || state.robot;
  ui.robot.replaceChildren();
  if (!robots.length) {
    ui.robot.append(new Option("(no robot seen yet)", ""));
  }
  for (const r of robots) {
    const flags = [r.connected ? "connected" : "offline"];
    if (r.busy) flags.push(`busy: ${r.active_state}`);
    ui.robot.append(new Option(`${r.id} (${flags.join(", ")})`, r.id));
  }
  const ids = robots.map((r) => r.id);
  const chosen = ids.includes(previous) ? previous : ids[0] || "";
  ui.robot.value = chosen;
  if (chosen !== state.robot || (chosen && !state.source)) selectRobot(chosen);
}

async function refreshRobots() {
  try {
    renderRobots(await api("GET", "v1/robots"));
  } catch (err) {
    say(`robots: ${err.message}`, "error");
  }
}

async function refreshServices() {
  try {
    const s = await api("GET", "v1/services");
    ui.services.textContent = s.ready ? "services: ready" : `missing: ${s.missing.join(", ")}`;
    ui.services.className = `pill ${s.ready ? "ok" : "bad"}`;
  } catch (err) {
    ui.services.textContent = "services: ?";
    ui.services.className = "pill bad";
  }
}

function selectRobot(robot) {
  state.robot = robot;
  if (robot) localStorage.setItem(ROBOT_STORAGE, robot);
  openStream();
}

// ------------------------------------------------------------------------------- stream

function setStream(text, kind) {
  ui.streamState.textContent = `stream: ${text}`;
  ui.streamState.className = `pill ${kind || ""}`;
  document.body.dataset.stream = text;
}

function closeStream() {
  if (state.source) state.source.close();
  state.source = null;
  clearTimeout(state.reopenTimer);
}

function openStream() {
  closeStream();
  if (!state.robot) {
    setStream("closed");
    return;
  }
  let url = `v1/robots/${encodeURIComponent(state.robot)}/stream`;
  if (state.key) url += `?token=${encodeURIComponent(state.key)}`;
  const source = new EventSource(url);
  state.source = source;
  setStream("connecting");
  source.addEventListener("open", () => setStream("open", "ok"));
  source.addEventListener("frame", (e) => showFrame(JSON.parse(e.data)));
  source.addEventListener("task", (e) => showTask(JSON.parse(e.data)));
  source.addEventListener("robot", (e) => showRobot(JSON.parse(e.data)));
  source.addEventListener("error", () => {
    if (source !== state.source) return;
    if (source.readyState === EventSource.CLOSED) {
      // Refused (401, 404, ...): EventSource gives up; try again a little later.
      setStream("refused (check the API key)", "bad");
      state.reopenTimer = setTimeout(openStream, 3000);
    } else {
      setStream("reconnecting");
    }
  });
}

function showFrame(f) {
  ui.live.src = f.image;
  ui.live.dataset.frameId = String(f.camera_frame_id);
  ui.live.classList.add("shown");
  state.frame = f;
  state.frameAt = Date.now();
  describeFrame();
}

// The frame line, refreshed every second so that its age keeps counting between frames.
function describeFrame() {
  const f = state.frame;
  if (!f) return;
  const age = f.age_ms + (Date.now() - state.frameAt);
  let ageText = `age ${Math.round(age)} ms`;
  let liveness = "live";
  if (age > IDLE_AFTER_MS) {
    const secs = (age / 1000).toFixed(age < 10000 ? 1 : 0);
    if (state.busy) {
      liveness = "stalled";
      ageText = `no new frame for ${secs} s while a task runs`;
    } else {
      liveness = "idle";
      ageText = `robot idle (no task running): last frame ${secs} s ago`;
    }
  }
  ui.frameInfo.dataset.liveness = liveness;
  const parts = [`frame ${f.camera_frame_id}`, `${f.width}x${f.height}`, ageText];
  if (f.mask) {
    parts.push(`mask "${f.mask.prompt}" ${(100 * f.mask.coverage).toFixed(1)} %`);
    parts.push(`segmenter ${f.mask.latency_ms} ms`);
  } else {
    parts.push("no current mask");
  }
  if (f.constraints) {
    parts.push(
      f.constraints.found
        ? `|e| ${f.constraints.error_px == null ? "-" : f.constraints.error_px.toFixed(1)} px`
        : f.constraints.reason,
    );
  }
  ui.frameInfo.textContent = parts.join(" · ");
}

function showRobot(r) {
  state.busy = Boolean(r.busy);
  describeFrame();
  const bits = [r.connected ? "connected" : "not connected"];
  if (r.busy) bits.push(`busy with ${r.active_task}`);
  ui.robotState.textContent = bits.join(", ");
  refreshRobots(); // the list's labels (connected, busy) follow at once
}

function fmt(value, digits) {
  return value == null ? "–" : Number(value).toFixed(digits);
}

function showTask(t) {
  state.task = t;
  const name = t ? t.state : "no task";
  ui.taskState.textContent = name;
  ui.taskState.className = `state state-${t ? t.state : "none"}`;
  ui.taskState.dataset.state = t ? t.state : "";
  ui.taskId.textContent = t ? t.id : "–";
  ui.taskPrompt.textContent = t ? t.prompt : "–";
  ui.taskReason.textContent = t && t.reason ? t.reason : "–";
  ui.taskStep.textContent = t ? String(t.step) : "–";
  ui.taskError.textContent = t ? fmt(t.error_norm, 3) : "–";
  const active = t && !TERMINAL.has(t.state);
  ui.cancel.disabled = !active || t.cancel_requested;
  drawPlot(t ? t.history : []);
}

// ------------------------------------------------------------------------------- plot

function niceStep(span, ticks) {
  const raw = span / Math.max(1, ticks);
  const mag = 10 ** Math.floor(Math.log10(raw));
  const norm = raw / mag;
  return (norm < 1.5 ? 1 : norm < 3 ? 2 : norm < 7 ? 5 : 10) * mag;
}

function drawPlot(history) {
  const canvas = ui.plot;
  const dpr = window.devicePixelRatio || 1;
  const cssW = canvas.clientWidth || 360;
  const cssH = canvas.clientHeight || 200;
  canvas.width = Math.round(cssW * dpr);
  canvas.height = Math.round(cssH * dpr);
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, cssW, cssH);
  canvas.dataset.points = String(history.length);
  const left = 44;
  const right = 10;
  const top = 22;
  const bottom = 26;
  const w = cssW - left - right;
  const h = cssH - top - bottom;
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillStyle = "#8c98a5";
  ctx.strokeStyle = "#2c343d";
  ctx.lineWidth = 1;
  ctx.fillText("|e| per servo step", left, 14);
  if (!history.length) {
    ctx.fillText("no error history yet", left + 8, top + h / 2);
    return;
  }
  const steps = history.map((r) => r[0]);
  const errs = history.map((r) => r[1]);
  const x0 = Math.min(...steps);
  const x1 = Math.max(x0 + 1, Math.max(...steps));
  const yMax = Math.max(...errs) * 1.08 || 1;
  const sx = (s) => left + ((s - x0) / (x1 - x0)) * w;
  const sy = (e) => top + h - (e / yMax) * h;
  const yStep = niceStep(yMax, 4);
  ctx.textAlign = "right";
  for (let v = 0; v <= yMax + 1e-9; v += yStep) {
    const y = sy(v);
    ctx.beginPath();
    ctx.moveTo(left, y);
    ctx.lineTo(left + w, y);
    ctx.stroke();
    ctx.fillText(yStep >= 1 ? v.toFixed(0) : v.toPrecision(2), left - 6, y + 4);
  }
  ctx.textAlign = "center";
  const xStep = niceStep(x1 - x0, 5);
  for (let s = Math.ceil(x0 / xStep) * xStep; s <= x1; s += xStep) {
    ctx.fillText(String(Math.round(s)), sx(s), top + h + 16);
  }
  ctx.strokeStyle = "#3d8bfd";
  ctx.lineWidth = 2;
  ctx.beginPath();
  history.forEach((r, i) => (i ? ctx.lineTo(sx(r[0]), sy(r[1])) : ctx.moveTo(sx(r[0]), sy(r[1]))));
  ctx.stroke();
  const last = history[history.length - 1];
  ctx.fillStyle = "#3d8bfd";
  ctx.beginPath();
  ctx.arc(sx(last[0]), sy(last[1]), 3, 0, 2 * Math.PI);
  ctx.fill();
}

// ------------------------------------------------------------------------------- actions

async function startTask(event) {
  event.preventDefault();
  const constraints = [...document.querySelectorAll("#constraints input:checked")].map(
    (c) => c.value,
  );
  if (!state.robot) {
    say("no robot selected: start a robot (e.g. `promptservo sim`) and wait for it", "error");
    return;
  }
  ui.start.disabled = true;
  try {
    const task = await api("POST", "v1/tasks", {
      robot: state.robot,
      prompt: ui.prompt.value,
      constraints,
      grasp: ui.grasp.checked,
    });
    showTask(task);
    say(`task ${task.id} queued on ${task.robot}`, "ok");
  } catch (err) {
    say(`start: ${err.message}`, "error");
  } finally {
    ui.start.disabled = false;
  }
}

async function cancelTask() {
  if (!state.task) return;
  ui.cancel.disabled = true;
  try {
    const task = await api("DELETE", `v1/tasks/${encodeURIComponent(state.task.id)}`);
    showTask(task);
    say(`cancel of ${task.id} sent`, "ok");
  } catch (err) {
    say(`cancel: ${err.message}`, "error");
    ui.cancel.disabled = false;
  }
}

function saveKey(event) {
  event.preventDefault();
  state.key = ui.key.value.trim();
  if (state.key) localStorage.setItem(KEY_STORAGE, state.key);
  else localStorage.removeItem(KEY_STORAGE);
  say(state.key ? "API key saved in this browser" : "API key cleared", "ok");
  refreshRobots();
  refreshServices();
  openStream();
}

// Opening the page as /?token=KEY stores the key like the form does, then drops it from the
// address bar (and so from the history and any link copied from it).
function keyFromAddress() {
  const params = new URLSearchParams(window.location.search);
  if (!params.has("token")) return;
  const key = (params.get("token") || "").trim();
  params.delete("token");
  const rest = params.toString();
  window.history.replaceState(null, "", window.location.pathname + (rest ? `?${rest}` : ""));
  if (!key) return;
  state.key = key;
  localStorage.setItem(KEY_STORAGE, key);
  say("API key taken from the address and saved in this browser", "ok");
}

function init() {
  keyFromAddress();
  ui.key.value = state.key;
  $("key-form").addEventListener("submit", saveKey);
  $("task-form").addEventListener("submit", startTask);
  ui.cancel.addEventListener("click", cancelTask);
  ui.robot.addEventListener("change", () => selectRobot(ui.robot.value));
  drawPlot([]);
  refreshRobots();
  refreshServices();
  setInterval(refreshRobots, ROBOTS_EVERY_MS);
  setInterval(refreshServices, SERVICES_EVERY_MS);
  setInterval(describeFrame, 1000);
}

init();
