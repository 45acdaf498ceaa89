// The pilot console's page: draws the actor's telemetry and sends the person's sticks.
// Input goes out every 50 ms while the fly key is held (the console ends a take-over 0.3 s after the last
// fresh input, so a frozen or hidden tab hands back by itself), at once on a press or a release.
"use strict";

const INPUT_PERIOD_MS = 50;
const DEADZONE = 0.08;
const COLORS = { policy: "#2d6cdf", expert: "#c0392b", person: "#e67e22" };
const PITCH_KEYS = { KeyW: 1, ArrowUp: 1, KeyS: -1, ArrowDown: -1 };
const ROLL_KEYS = { KeyD: 1, ArrowRight: 1, KeyA: -1, ArrowLeft: -1 };
const HOLD_KEY = "Space";

let ws = null;
let cfg = { key_stick: 0.6, stale_s: 0.3, watch: false };
let seq = 0;
let holding = false;
let pendingPress = null; // unix ms of the press, sent with the first message of a take-over
const keys = new Set();
const scenes = new Map(); // scene index -> map JSON (or a pending promise)
let trail = [];
let trailEpisode = null;
let lastFrame = null;

const $ = (id) => document.getElementById(id);

function connect() {
  const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws";
  ws = new WebSocket(url);
  ws.onopen = () => {
    $("link").textContent = "live"; $("link").className = "link up";
    ws.send(JSON.stringify({ type: "drawn", n: 0 })); // this page says what it drew: the console paces frames
  };
  ws.onclose = () => {
    $("link").textContent = "offline"; $("link").className = "link down";
    setTimeout(connect, 1000);
  };
  ws.onmessage = (ev) => {
    let msg;
    try { msg = JSON.parse(ev.data); } catch { return; }
    if (msg.type === "hello") hello(msg);
    else if (msg.type === "frame") {
      frame(msg);
      // drawn: the console sends the next frame only now, so a slow page gets the newest, never a queue
      if (ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ type: "drawn", n: msg.n }));
    }
    else if (msg.type === "eval") showEval(msg);
    else if (msg.type === "control") control(msg);
  };
}

function hello(msg) {
  cfg = msg;
  $("ident").textContent = `run ${msg.run} · actor ${msg.actor} · fallback ${msg.watch ? "(watch only)" : msg.expert_mode}`;
  $("stale").textContent = String(msg.stale_s);
}

// --- input --------------------------------------------------------------------------------------------

function keySticks() {
  let pitch = 0, roll = 0;
  for (const k of keys) { pitch += PITCH_KEYS[k] || 0; roll += ROLL_KEYS[k] || 0; }
  const s = cfg.key_stick;
  return [Math.max(-1, Math.min(1, pitch)) * s, Math.max(-1, Math.min(1, roll)) * s];
}

function padState() {
  const pads = navigator.getGamepads ? navigator.getGamepads() : [];
  for (const pad of pads) {
    if (!pad || !pad.connected) continue;
    const hold = (pad.buttons[0] && pad.buttons[0].pressed) || (pad.buttons[7] && pad.buttons[7].value > 0.5);
    const dz = (v) => (Math.abs(v) < DEADZONE ? 0 : v);
    return { hold: !!hold, pitch: -dz(pad.axes[1] || 0), roll: dz(pad.axes[0] || 0) };
  }
  return null;
}

function sendInput(hold, pitch, roll, source) {
  if (!ws || ws.readyState !== WebSocket.OPEN || cfg.watch) return;
  const msg = { type: "input", seq: ++seq, hold, pitch, roll, source, t_key: null };
  if (hold && pendingPress !== null) { msg.t_key = pendingPress; pendingPress = null; }
  ws.send(JSON.stringify(msg));
}

function inputTick() {
  const pad = padState();
  let hold = keys.has(HOLD_KEY), sticks = keySticks(), source = "keyboard";
  if (pad && pad.hold) {
    if (!hold && !holding) pendingPress = performance.timeOrigin + performance.now();
    hold = true; sticks = [pad.pitch, pad.roll]; source = "gamepad";
  }
  if (hold || holding) sendInput(hold, sticks[0], sticks[1], source);
  holding = hold;
}

function releaseAll() {
  keys.clear();
  if (holding) { sendInput(false, 0, 0, "keyboard"); holding = false; }
}

document.addEventListener("keydown", (e) => {
  if (e.code === HOLD_KEY || e.code in PITCH_KEYS || e.code in ROLL_KEYS) e.preventDefault();
  if (e.repeat) return;
  if (e.code === HOLD_KEY && !keys.has(HOLD_KEY)) pendingPress = performance.timeOrigin + e.timeStamp;
  keys.add(e.code);
  inputTick(); // a press goes out now, not at the next tick
});
document.addEventListener("keyup", (e) => { keys.delete(e.code); inputTick(); });
window.addEventListener("blur", releaseAll); // a key released in another window never reaches us
document.addEventListener("visibilitychange", () => { if (document.hidden) releaseAll(); });
window.addEventListener("pagehide", releaseAll);
setInterval(inputTick, INPUT_PERIOD_MS);

// --- drawing ------------------------------------------------------------------------------------------

function frame(f) {
  lastFrame = f;
  drawDepth(f);
  if (trailEpisode !== f.episode) { trail = []; trailEpisode = f.episode; }
  trail.push([f.pos[0], f.pos[1], f.who]);
  if (trail.length > 2000) trail.shift();
  drawMap(f);
  drawSticks(f);
  const who = $("who");
  // a real drone's take-over is its pilot on the radio (the MAVSDK actor), never the simulated expert
  const expertName = f.backend === "mavsdk" ? "pilot on the radio flying" : "simulated expert flying";
  who.textContent = { policy: "policy flying", expert: expertName, person: "person flying" }[f.who];
  who.className = "who " + f.who;
  $("scene").textContent = f.scenario >= 0 ? String(f.scenario) : "real drone";
  $("s-version").textContent = f.version;
  $("s-step").textContent = `${f.episode % 100000} / ${f.step}`;
  $("s-reward").textContent = f.reward.toFixed(1);
  $("s-interv").textContent = `${f.interventions} (${(100 * f.interventions / Math.max(1, f.step + 1)).toFixed(0)}%)`;
  $("s-p").textContent = f.p.toFixed(2);
  $("s-rate").textContent = f.steps_per_s.toFixed(0);
  $("s-fps").textContent = `${f.fps.toFixed(0)}, ${Math.max(0, Date.now() - f.t * 1000).toFixed(0)} ms`;
}

function drawDepth(f) {
  const c = $("depth"), ctx = c.getContext("2d");
  const [h, w] = f.depth_shape;
  const raw = atob(f.depth);
  const img = ctx.createImageData(w, h);
  for (let i = 0; i < w * h; i++) {
    const v = 255 - raw.charCodeAt(i); // nearer is brighter
    img.data[4 * i] = v; img.data[4 * i + 1] = Math.min(255, v * 0.85 + 20); img.data[4 * i + 2] = Math.min(255, v * 0.6 + 40);
    img.data[4 * i + 3] = 255;
  }
  const tmp = new OffscreenCanvas(w, h);
  tmp.getContext("2d").putImageData(img, 0, 0);
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(tmp, 0, 0, c.width, c.height);
}

function sceneMap(index) {
  if (index < 0) return null;
  const s = scenes.get(index);
  if (s && !(s instanceof Promise)) return s;
  if (!s) {
    scenes.set(index, fetch(`/api/scene/${index}`).then((r) => r.json()).then((j) => { scenes.set(index, j); }).catch(() => scenes.delete(index)));
  }
  return null;
}

function drawMap(f) {
  const c = $("map"), ctx = c.getContext("2d");
  const x0 = -1, x1 = 11, y0 = -2, y1 = 12.5;
  const sx = Math.min(c.width / (x1 - x0), c.height / (y1 - y0)), sy = sx; // one scale: rotated boxes stay true
  const X = (x) => (x - x0) * sx, Y = (y) => c.height - (y - y0) * sy;
  ctx.fillStyle = "#0b0d10"; ctx.fillRect(0, 0, c.width, c.height);
  const m = sceneMap(f.scenario);
  if (m) {
    ctx.strokeStyle = "#2ecc71"; ctx.setLineDash([6, 4]); ctx.beginPath();
    ctx.moveTo(X(m.arena_x[0]), Y(m.goal_y)); ctx.lineTo(X(m.arena_x[1]), Y(m.goal_y)); ctx.stroke(); ctx.setLineDash([]);
    ctx.fillStyle = "#2ecc71"; ctx.beginPath(); ctx.arc(X(m.goal[0]), Y(m.goal[1]), 5, 0, 2 * Math.PI); ctx.fill();
    ctx.strokeStyle = "#778"; ctx.strokeRect(X(m.start[0]) - 5, Y(m.start[1]) - 5, 10, 10);
    for (const o of m.obstacles) {
      ctx.fillStyle = o.kind === "side_wall" ? "#4a5260" : o.kind === "bucket" ? "#b08d57" : "#8a93a3";
      if (o.r > 0) {
        ctx.beginPath(); ctx.arc(X(o.x), Y(o.y), o.r * sx, 0, 2 * Math.PI); ctx.fill();
      } else {
        ctx.save(); ctx.translate(X(o.x), Y(o.y)); ctx.rotate(-o.yaw);
        ctx.fillRect(-o.hx * sx, -o.hy * sy, 2 * o.hx * sx, 2 * o.hy * sy); ctx.restore();
      }
    }
  }
  ctx.lineWidth = 2;
  for (let i = 1; i < trail.length; i++) {
    ctx.strokeStyle = COLORS[trail[i][2]] || "#888";
    ctx.beginPath(); ctx.moveTo(X(trail[i - 1][0]), Y(trail[i - 1][1])); ctx.lineTo(X(trail[i][0]), Y(trail[i][1])); ctx.stroke();
  }
  ctx.lineWidth = 1;
  const yaw = f.att[2], px = X(f.pos[0]), py = Y(f.pos[1]), r = 9;
  ctx.fillStyle = COLORS[f.who] || "#fff";
  ctx.beginPath();
  ctx.moveTo(px + r * Math.cos(yaw), py - r * Math.sin(yaw));
  ctx.lineTo(px + r * Math.cos(yaw + 2.5), py - r * Math.sin(yaw + 2.5));
  ctx.lineTo(px + r * Math.cos(yaw - 2.5), py - r * Math.sin(yaw - 2.5));
  ctx.closePath(); ctx.fill();
}

function drawSticks(f) {
  const c = $("sticks"), ctx = c.getContext("2d");
  ctx.fillStyle = "#0b0d10"; ctx.fillRect(0, 0, c.width, c.height);
  const cx = c.width / 2, cy = c.height / 2, R = c.height / 2 - 10;
  ctx.strokeStyle = "#333a44"; ctx.strokeRect(cx - R, cy - R, 2 * R, 2 * R);
  ctx.beginPath(); ctx.moveTo(cx - R, cy); ctx.lineTo(cx + R, cy); ctx.moveTo(cx, cy - R); ctx.lineTo(cx, cy + R); ctx.stroke();
  // roll right, pitch (forward) up
  const dot = (a, color, size) => {
    ctx.fillStyle = color; ctx.beginPath(); ctx.arc(cx + a[1] * R, cy - a[0] * R, size, 0, 2 * Math.PI); ctx.fill();
  };
  if (f.sim_a_ref) dot(f.sim_a_ref, COLORS.expert, 5);
  dot(f.a_ref, f.who === "person" ? COLORS.person : COLORS.expert, 7);
  dot(f.action, COLORS.policy, 6);
  ctx.fillStyle = "#9aa7b4"; ctx.font = "11px system-ui";
  ctx.fillText(`policy ${f.action.map((v) => v.toFixed(2)).join(", ")}`, 8, 14);
  ctx.fillText(`${f.who === "person" ? "person" : "expert"} ${f.a_ref.map((v) => v.toFixed(2)).join(", ")}`, 8, 28);
  ctx.fillText("pitch ↑ roll →", c.width - 88, c.height - 8);
}

function showEval(e) {
  $("eval").textContent = `version ${e.version}: R_NT ${e.r_nt.toFixed(1)}, R_IAT ${e.r_iat.toFixed(1)}, ` +
    `IR ${(100 * e.ir).toFixed(1)}%, collisions ${(100 * e.collision_rate_nt).toFixed(0)}%, ` +
    `success ${(100 * e.success_rate_nt).toFixed(0)}% (${e.n_scenes} scenes)`;
}

function control(c) {
  const el = $("control");
  const text = cfg.watch ? "watch only: take-over is off" :
    { flying: "YOU ARE FLYING", watching: "watching: hold Space to fly", busy: "another tab is flying" }[c.role];
  el.textContent = text; el.className = "control " + (cfg.watch ? "watching" : c.role);
  if (c.last && c.last.press_to_first_g1_ms !== null) {
    $("latency").textContent = `last take-over: key to first g = 1 step ${c.last.press_to_first_g1_ms} ms` +
      (c.last.end_reason ? `, ended (${c.last.end_reason})` : "");
  }
}

connect();
