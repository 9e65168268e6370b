// The uss-serve operator console: polls the server's /console/api and draws what each robot sees and does.
//
// Live: the session list every second; an opened session's state 4 times a second and its views whenever a
// newer frame was stepped (at most as often). Naming a target: "Name target" freezes the last stepped frames on
// the server, the operator draws on them (box, point, mask) or types a text, and "Track" sends the prompt; the
// server opens a new epoch on exactly those frames. Pixel coordinates sent are the frame's own (the protocol's:
// top-left corner (0, 0), bottom-right (width, height)). Robot frame: +x forward, +y left; metres.
"use strict";

const API = "/console/api/sessions";
const LIST_PERIOD_MS = 1000;
const SESSION_PERIOD_MS = 250;
const POST_HEADERS = { "content-type": "application/json", "x-uss-console": "1" };

const $ = (id) => document.getElementById(id);
let current = null; // id of the opened session
let frozen = null; // {seq, sizes} while a target is being named
let drawing = null; // the operator's drawing on the frozen frames: {view, kind, ...}
let lastSeq = -1;
let timer = null;

async function getJSON(url) {
  const reply = await fetch(url, { headers: { accept: "application/json" }, cache: "no-store" });
  if (reply.status === 401) { location.reload(); throw new Error("logged out"); }
  const body = await reply.json();
  if (!reply.ok) throw new Error(body.message || reply.statusText);
  return body;
}

async function post(url, body) {
  const reply = await fetch(url, { method: "POST", headers: POST_HEADERS, body: JSON.stringify(body || {}) });
  const answer = await reply.json();
  if (!reply.ok) throw new Error(`${answer.code}: ${answer.message}`);
  return answer;
}

function fmt(values, digits = 2) {
  return values == null ? "–" : values.map((v) => v.toFixed(digits)).join(", ");
}

function describePrompt(p) {
  if (!p) return "no target";
  if (p.type === "text") return `text "${p.text}"`;
  if (p.type === "box") return `box [${fmt(p.box, 0)}] on view ${p.view}`;
  if (p.type === "point") return `point [${fmt(p.point, 0)}] on view ${p.view}`;
  return `mask (${p.mask_pixels ?? "?"} px) on view ${p.view}`;
}

function stateOf(s) {
  if (s.stopped) return ["stopped", "STOPPED"];
  if (s.waiting) return ["waiting", "waiting for a target"];
  if (s.hold === null && s.result && s.result.fallback) return ["fallback", "fallback"];
  return ["tracking", "tracking"];
}

// --- the session list -----------------------------------------------------------------------------------------
async function refreshList() {
  const { sessions } = await getJSON(API);
  $("no-sessions").hidden = sessions.length > 0;
  const cards = $("session-cards");
  cards.replaceChildren(...sessions.map(card));
}

function card(s) {
  const el = document.createElement("div");
  el.className = "card";
  el.dataset.id = s.id;
  const img = document.createElement("img");
  img.alt = "front view";
  if (s.steps > 0) img.src = `${API}/${s.id}/views/0?t=${s.steps}`;
  const [cls, label] = stateOf(s);
  // Text only (textContent, never innerHTML): prompts and error messages come from robots, not from this page.
  const meta = document.createElement("div");
  meta.className = "meta";
  const line = (text, className) => {
    const span = document.createElement("div");
    span.textContent = text;
    if (className) span.className = className;
    return span;
  };
  const title = line(`${s.id} `);
  const badge = document.createElement("span");
  badge.className = `badge ${cls}`;
  badge.textContent = label;
  title.append(badge);
  meta.append(title, line(describePrompt(s.prompt)),
    line(`${s.fps.toFixed(1)} FPS · round trip ${s.round_trip_ms ?? "–"} ms · server ${s.server_ms ?? "–"} ms · ` +
      `${s.connected ? "connected" : "link down"}`),
    line(`presence ${fmt(s.presence)}`));
  if (s.last_error) meta.append(line(`${s.last_error.code}: ${s.last_error.message}`, "error"));
  el.append(img, meta);
  el.addEventListener("click", () => openSession(s.id));
  return el;
}

// --- one session --------------------------------------------------------------------------------------------------
function openSession(id) {
  current = id;
  history.replaceState(null, "", `#${id}`); // a link to this session's view
  frozen = drawing = null;
  lastSeq = -1;
  $("list").hidden = true;
  $("session").hidden = false;
  $("views").replaceChildren();
  setNaming(false);
  schedule();
}

function closeSession() {
  current = null;
  history.replaceState(null, "", location.pathname);
  $("session").hidden = true;
  $("list").hidden = false;
  schedule();
}

function viewElement(i) {
  let el = document.querySelector(`.view[data-view="${i}"]`);
  if (el) return el;
  el = document.createElement("div");
  el.className = "view";
  el.dataset.view = i;
  const canvas = document.createElement("canvas");
  canvas.dataset.view = i;
  const label = document.createElement("span");
  label.className = "label";
  label.id = `presence-${i}`;
  const bar = document.createElement("div");
  bar.className = "bar";
  el.append(canvas, label, bar);
  el.image = null; // the frame drawn on the canvas
  attachDrawing(canvas, i);
  $("views").append(el);
  return el;
}

async function refreshSession() {
  const s = await getJSON(`${API}/${current}`);
  const [cls, label] = stateOf(s);
  $("session-id").textContent = s.id;
  $("state").className = `badge ${cls}`;
  $("state").textContent = label;
  $("epoch").textContent = s.epoch;
  $("prompt-desc").textContent = describePrompt(s.prompt);
  $("stop").hidden = s.stopped;
  $("release").hidden = !s.stopped;
  const r = s.result;
  $("velocity").textContent = r ? `vx ${r.velocity[0].toFixed(2)} m/s, vy ${r.velocity[1].toFixed(2)} m/s, ` +
    `yaw ${r.velocity[2].toFixed(2)} rad/s` : "–";
  $("hold").textContent = r ? (r.hold ?? "none") : "–";
  $("fallback").textContent = r ? String(r.fallback) : "–";
  $("rate").textContent = `${s.steps} / ${s.fps.toFixed(1)}`;
  $("timing").textContent = r ? `total ${r.timing.total_ms} ms (decode ${r.timing.decode_ms}, inference ` +
    `${r.timing.inference_ms}); robot's round trip ${s.round_trip_ms ?? "–"} ms` : "–";
  $("dropped").textContent = r ? r.dropped : "–";
  $("last-error").textContent = s.last_error ? `${s.last_error.code}: ${s.last_error.message}` : "none";
  s.views.forEach((v, i) => {
    const el = viewElement(i);
    const p = s.presence ? s.presence[i] : null;
    el.querySelector(".label").textContent = `view ${i} · presence ${p == null ? "–" : p.toFixed(2)}`;
    el.querySelector(".bar").style.width = `${Math.round(100 * (p ?? 0))}%`;
  });
  drawPlan(r);
  if (!frozen && r && r.seq !== lastSeq) {
    lastSeq = r.seq;
    s.views.forEach((_, i) => loadFrame(i, `${API}/${current}/views/${i}?t=${r.seq}`));
  }
}

function loadFrame(i, url) {
  const img = new Image();
  img.onload = () => {
    const el = viewElement(i);
    el.image = img;
    redraw(i);
  };
  img.src = url;
}

function redraw(i) {
  const el = viewElement(i);
  const canvas = el.querySelector("canvas");
  const img = el.image;
  if (!img) return;
  const size = frozen ? frozen.sizes[i] : [img.naturalWidth, img.naturalHeight];
  if (canvas.width !== size[0] || canvas.height !== size[1]) [canvas.width, canvas.height] = size;
  const ctx = canvas.getContext("2d");
  ctx.drawImage(img, 0, 0, canvas.width, canvas.height);
  if (drawing && drawing.view === i) drawShape(ctx, drawing);
}

function drawPlan(r) {
  const canvas = $("plan");
  const ctx = canvas.getContext("2d");
  const w = canvas.width, h = canvas.height;
  const m = 80; // pixels per metre
  const ox = w / 2, oy = h - 30; // the robot
  ctx.clearRect(0, 0, w, h);
  ctx.strokeStyle = "#21262d";
  for (let k = -4; k <= 8; k++) { // 0.5 m grid
    ctx.beginPath(); ctx.moveTo(0, oy - k * m / 2); ctx.lineTo(w, oy - k * m / 2); ctx.stroke();
    ctx.beginPath(); ctx.moveTo(ox + k * m / 2, 0); ctx.lineTo(ox + k * m / 2, h); ctx.stroke();
  }
  const toPx = ([x, y]) => [ox - y * m, oy - x * m]; // +x forward is up, +y left is left
  const path = (points, colour) => {
    ctx.strokeStyle = ctx.fillStyle = colour;
    ctx.beginPath();
    ctx.moveTo(ox, oy);
    points.map(toPx).forEach(([px, py]) => ctx.lineTo(px, py));
    ctx.stroke();
    points.map(toPx).forEach(([px, py]) => { ctx.beginPath(); ctx.arc(px, py, 3, 0, 7); ctx.fill(); });
  };
  ctx.fillStyle = "#58a6ff";
  ctx.beginPath(); ctx.moveTo(ox, oy - 10); ctx.lineTo(ox - 7, oy + 7); ctx.lineTo(ox + 7, oy + 7); ctx.fill();
  if (!r) return;
  path(r.waypoints, "#8b949e");
  path(r.plan, "#3fb950");
}

// --- naming the target ------------------------------------------------------------------------------------------
function setNaming(on) {
  $("naming").hidden = !on;
  $("freeze").hidden = on;
  document.querySelectorAll(".view").forEach((el) => el.classList.toggle("frozen", on));
  updateTrackButton();
}

function tool() {
  return document.querySelector('input[name="tool"]:checked').value;
}

function updateTrackButton() {
  const text = $("text-input").value.trim();
  $("track").disabled = !(frozen && (tool() === "text" ? text : drawing));
}

async function freeze() {
  try {
    frozen = await post(`${API}/${current}/freeze`);
    drawing = null;
    setNaming(true);
    frozen.sizes.forEach((_, i) => loadFrame(i, `${API}/${current}/views/${i}?pinned=1&t=${frozen.seq}`));
    status(`frozen at frame ${frozen.seq}: draw the target, then Track`);
  } catch (err) { status(String(err.message || err)); }
}

function backToLive() {
  frozen = drawing = null;
  lastSeq = -1;
  setNaming(false);
  status("");
}

function framePoint(canvas, event) {
  const rect = canvas.getBoundingClientRect();
  const x = (event.clientX - rect.left) / rect.width * canvas.width;
  const y = (event.clientY - rect.top) / rect.height * canvas.height;
  return [Math.min(Math.max(x, 0), canvas.width), Math.min(Math.max(y, 0), canvas.height)];
}

function attachDrawing(canvas, view) {
  let down = false;
  canvas.addEventListener("mousedown", (event) => {
    if (!frozen) return;
    const t = tool();
    const p = framePoint(canvas, event);
    down = true;
    if (t === "box") drawing = { view, kind: "box", from: p, to: p };
    else if (t === "point") { drawing = { view, kind: "point", at: p }; down = false; }
    else if (t === "mask") {
      if (!drawing || drawing.kind !== "mask" || drawing.view !== view) drawing = newMask(view, canvas);
      paint(drawing, p);
    }
    redrawAll();
    updateTrackButton();
  });
  canvas.addEventListener("mousemove", (event) => {
    if (!down || !drawing || drawing.view !== view) return;
    const p = framePoint(canvas, event);
    if (drawing.kind === "box") drawing.to = p;
    else if (drawing.kind === "mask") paint(drawing, p);
    redraw(view);
  });
  window.addEventListener("mouseup", () => { down = false; });
}

function newMask(view, canvas) {
  const layer = document.createElement("canvas");
  [layer.width, layer.height] = [canvas.width, canvas.height];
  return { view, kind: "mask", layer, radius: Math.max(3, Math.round(canvas.width / 40)) };
}

function paint(d, [x, y]) {
  const ctx = d.layer.getContext("2d");
  ctx.fillStyle = "#fff";
  ctx.beginPath(); ctx.arc(x, y, d.radius, 0, 7); ctx.fill();
}

function redrawAll() {
  document.querySelectorAll(".view").forEach((el) => redraw(Number(el.dataset.view)));
}

function drawShape(ctx, d) {
  ctx.lineWidth = Math.max(2, ctx.canvas.width / 200);
  ctx.strokeStyle = "#58a6ff";
  if (d.kind === "box") {
    const [x1, y1] = d.from, [x2, y2] = d.to;
    ctx.strokeRect(Math.min(x1, x2), Math.min(y1, y2), Math.abs(x2 - x1), Math.abs(y2 - y1));
  } else if (d.kind === "point") {
    ctx.beginPath(); ctx.arc(d.at[0], d.at[1], ctx.lineWidth * 3, 0, 7); ctx.stroke();
  } else {
    ctx.globalAlpha = 0.45;
    ctx.drawImage(d.layer, 0, 0);
    ctx.globalAlpha = 1;
  }
}

function promptOf() {
  const t = tool();
  if (t === "text") return { type: "text", text: $("text-input").value.trim() };
  const d = drawing;
  const round = (v) => Math.round(v * 10) / 10;
  if (d.kind === "box") {
    const [x1, y1] = d.from, [x2, y2] = d.to;
    return { type: "box", view: d.view,
      box: [Math.min(x1, x2), Math.min(y1, y2), Math.max(x1, x2), Math.max(y1, y2)].map(round) };
  }
  if (d.kind === "point") return { type: "point", view: d.view, point: d.at.map(round) };
  const png = d.layer.toDataURL("image/png").split(",")[1];
  return { type: "mask", view: d.view, mask_png: png };
}

async function track() {
  try {
    const answer = await post(`${API}/${current}/prompt`, promptOf());
    status(`tracking: ${answer.prompt_type} prompt, epoch ${answer.epoch}`);
    frozen = drawing = null;
    lastSeq = -1;
    setNaming(false);
  } catch (err) { status(String(err.message || err)); }
}

function status(text) { $("status").textContent = text; }

// --- polling --------------------------------------------------------------------------------------------------------
function schedule() {
  clearTimeout(timer);
  const tick = async () => {
    try {
      if (current) await refreshSession(); else await refreshList();
    } catch (err) {
      if (current && /unknown_session|no session/.test(String(err.message))) { status("the session has ended"); }
    }
    timer = setTimeout(tick, current ? SESSION_PERIOD_MS : LIST_PERIOD_MS);
  };
  tick();
}

$("back").addEventListener("click", closeSession);
$("freeze").addEventListener("click", freeze);
$("live").addEventListener("click", backToLive);
$("track").addEventListener("click", track);
$("clear").addEventListener("click", () => { drawing = null; redrawAll(); updateTrackButton(); });
$("text-input").addEventListener("input", updateTrackButton);
document.querySelectorAll('input[name="tool"]').forEach((r) => r.addEventListener("change", () => {
  drawing = null; redrawAll(); updateTrackButton();
}));
$("stop").addEventListener("click", () => post(`${API}/${current}/stop`).then(refreshSession, (e) => status(e.message)));
$("release").addEventListener("click", () => post(`${API}/${current}/release`).then(refreshSession,
  (e) => status(e.message)));
if (location.hash.length > 1) openSession(decodeURIComponent(location.hash.slice(1)));
else schedule();
