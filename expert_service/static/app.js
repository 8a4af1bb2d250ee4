"use strict";
// The operator page: draws the watched actor, sends the held keys (raw) and a heartbeat, shows the run.
const $ = (id) => document.getElementById(id);
const LAMBDA_NEVER = 1e29;
const HEARTBEAT_MS = 50;
const ECHO_MS = 20;
const REPLACED = 4001;  // closed because another page took over: wait for the person, never fight it
const STALE_MS = 1000;  // the server sends a status every 100 ms: a page without one for this long is stale
const state = { hello: null, status: null, view: null, scenes: {}, frame: null, held: new Set(), ws: null,
                lastOffer: null, audio: null, lastStatus: 0, lastSent: 0 };

function showConn(text, kind) {
  $("conn").textContent = text;
  $("conn").className = `pill ${kind}`;
  document.body.dataset.conn = kind;
}

function takeBack() {
  $("replaced").classList.remove("on");
  connect();
}
$("take-back").addEventListener("click", takeBack);

function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws${location.search}`);
  ws.binaryType = "blob";
  state.ws = ws;
  ws.onopen = () => { state.lastStatus = performance.now(); showConn("connected", "live"); sendKeys(); };
  ws.onclose = (event) => {
    if (state.ws !== ws) return;
    if (event.code === REPLACED) {
      showConn("replaced", "replaced");
      $("replaced").classList.add("on");
      return;
    }
    showConn("disconnected", "off");
    setTimeout(connect, 1000);
  };
  ws.onmessage = (event) => {
    heartbeatOnMessage();
    if (typeof event.data !== "string") { showFrame(event.data); return; }
    const msg = JSON.parse(event.data);
    if (msg.type === "hello") onHello(msg);
    else if (msg.type === "status") onStatus(msg);
    else if (msg.type === "view") onView(msg);
    else if (msg.type === "panel") onPanel(msg);
  };
}

function sendKeys() {
  if (state.ws && state.ws.readyState === WebSocket.OPEN) {
    state.ws.send(JSON.stringify({ type: "keys", keys: [...state.held], visible: !document.hidden }));
    state.lastSent = performance.now();
  }
}

// The heartbeat also rides on every message received: a timer alone slips on a loaded machine.
function heartbeatOnMessage() {
  if (performance.now() - state.lastSent >= ECHO_MS) sendKeys();
}

const CAPTURED = new Set(["ArrowUp", "ArrowDown", "ArrowLeft", "ArrowRight", " "]);
window.addEventListener("keydown", (e) => {
  if (CAPTURED.has(e.key)) e.preventDefault();
  unlockAudio();
  if (e.repeat || state.held.has(e.key)) return;
  state.held.add(e.key);
  sendKeys();
});
window.addEventListener("keyup", (e) => { state.held.delete(e.key); sendKeys(); });
window.addEventListener("blur", () => { state.held.clear(); sendKeys(); });
document.addEventListener("visibilitychange", () => { if (document.hidden) state.held.clear(); sendKeys(); });
window.addEventListener("click", unlockAudio);
setInterval(sendKeys, HEARTBEAT_MS);
setInterval(() => {
  const silent = performance.now() - state.lastStatus;
  if (state.ws && state.ws.readyState === WebSocket.OPEN && silent > STALE_MS)
    showConn(`stale: nothing from the server for ${(silent / 1000).toFixed(1)} s`, "stale");
}, 250);

function unlockAudio() {
  if (!state.audio) state.audio = new (window.AudioContext || window.webkitAudioContext)();
  if (state.audio.state === "suspended") state.audio.resume();
}

function beep() {
  unlockAudio();
  const ctx = state.audio, t = ctx.currentTime;
  [0, 0.16].forEach((dt, i) => {
    const osc = ctx.createOscillator(), gain = ctx.createGain();
    osc.frequency.value = i ? 1175 : 880;
    gain.gain.setValueAtTime(0.0001, t + dt);
    gain.gain.exponentialRampToValueAtTime(0.25, t + dt + 0.02);
    gain.gain.exponentialRampToValueAtTime(0.0001, t + dt + 0.14);
    osc.connect(gain).connect(ctx.destination);
    osc.start(t + dt); osc.stop(t + dt + 0.15);
  });
  document.body.dataset.beeps = String(Number(document.body.dataset.beeps || 0) + 1);
}

function onHello(msg) {
  state.hello = msg;
  $("env").textContent = `${msg.env_id} · ${msg.n_actions} actions · an actor you fly moves ${msg.pace_hz} steps a second`;
  $("lease-text").textContent = `This page tells the server it is here about 20 times a second. If it goes quiet for ` +
    `${msg.lease_ms} ms (the lease), your keys stop acting and the actor you fly waits for it; quiet for ` +
    `${msg.page_gone_s} s, closed or hidden, and the agent takes the actor back. So a key can never stay stuck.`;
  $("keymap").innerHTML = msg.keymap.map((row) =>
    `<tr data-action="${row.action}" data-keys="${row.keys}"><td>${row.keys.split("+").map(keyLabel).join(" + ")}</td>` +
    `<td>${row.action}</td><td>${row.label}</td></tr>`).join("");
}

function keyLabel(k) {
  const names = { up: "↑ / W", down: "↓ / S", left: "← / A", right: "→ / D", "(none)": "no key" };
  return `<kbd>${names[k] || k}</kbd>`;
}

const fmt = (x, d = 2) => (x === undefined || x === null ? "–" : Number(x).toFixed(d));
const fmtLam = (lam) => (lam >= LAMBDA_NEVER ? "∞" : fmt(lam, 3));
const count = (n) => Number(n).toLocaleString("en-US");
const secs = (s) => `${fmt(s, 1)} s`;

function onStatus(msg) {
  state.status = msg;
  state.lastStatus = performance.now();
  if ($("conn").classList.contains("stale")) showConn("connected", "live");
  const flying = msg.flying >= 0, head = msg.queue.length ? msg.queue[0] : null;
  const control = $("control");
  if (flying) {
    control.className = "control human";
    control.textContent = `YOU fly actor ${msg.flying}` + (msg.claimed ? " (claimed)" : "") + ` · ${fmt(msg.held_s, 1)} s`;
  } else if (head && msg.present) {
    control.className = "control offer";
    control.textContent = `actor ${head.actor} asks for you`;
  } else {
    control.className = "control agent";
    control.textContent = msg.present ? "agent flies" : msg.hidden ? "agent flies (this tab is hidden)"
      : "agent flies (page not live)";
  }
  $("scene").classList.toggle("human", flying);
  const alert = $("alert");
  const offered = !flying && head !== null;
  alert.classList.toggle("on", offered);
  if (offered) {
    $("alert-title").textContent = `Actor ${head.actor} asks for you`;
    $("alert-text").textContent = `the agent is unsure (b ${fmt(head.b, 3)} ≥ λ ${fmtLam(head.lam)}): ` +
      "press an arrow key (or Space) to fly it";
    $("alert-bar").style.width = `${Math.max(0, 100 * (1 - head.waited_s / head.timeout_s))}%`;
    const id = `${head.actor}`;
    if (state.lastOffer !== id) beep();
    state.lastOffer = id;
  } else state.lastOffer = null;
  alert.dataset.actor = offered ? head.actor : "";
  $("space-hint").innerHTML = spaceHint(msg, offered ? head : null);
  $("queue-count").textContent = msg.queue.length ? `(${msg.queue.length})` : "";
  $("queue").innerHTML = msg.queue.map((q) =>
    `<li data-actor="${q.actor}" data-priority="${q.b - q.lam}">actor ${q.actor} · b−λ ${fmt(q.b - Math.min(q.lam, 1e6), 3)} · ` +
    `waited ${fmt(q.waited_s, 1)} s</li>`).join("");
  $("queue-empty").hidden = msg.queue.length > 0;
  document.title = offered ? `(!) actor ${head.actor} asks for you · udwer` : "udwer operator";
  document.body.classList.toggle("asked", offered);
  $("actors").innerHTML = msg.actors.map((a) =>
    `<button data-actor="${a}" class="${a === msg.watch ? "watched" : ""}">actor ${a}</button>`).join("");
  for (const row of $("keymap").rows) row.classList.toggle("active", flying && row.dataset.keys === msg.keys);
  document.body.dataset.flying = String(msg.flying);
  showCost(msg.cost);
}

// What the person has paid (the actors' own counters, by the rule of the run's summary) and the budget left.
function showCost(c) {
  const card = $("cost");
  Object.assign(card.dataset, { flown: c.flown, handovers: c.handovers, attended: c.attended,
                                budgetLeft: c.budget.left, budgetSteps: c.budget.steps });
  if (!c.actors_reporting) {
    for (const id of ["cost-flown", "cost-handovers", "cost-attended"]) $(id).textContent = "–";
    for (const id of ["cost-flown-s", "cost-mean", "cost-attended-s"]) $(id).textContent = "";
    $("cost-rule").textContent = "The actors report what you have flown about once a second; none has reported yet.";
  } else showSpent(c);
  showBudget(c);
}

function showSpent(c) {
  $("cost-flown").textContent = `${count(c.flown)} steps`;
  $("cost-flown-s").textContent = secs(c.flown_s);
  $("cost-handovers").textContent = count(c.handovers);
  $("cost-mean").textContent = c.mean_handover_steps === null ? "" : `${fmt(c.mean_handover_steps, 1)} steps each`;
  $("cost-attended").textContent = `${count(c.attended)} steps`;
  $("cost-attended-s").textContent = secs(c.attended_s);
  const reaction = c.reaction_measured ? "your measured response time" : "1 s until you have answered a request";
  $("cost-rule").textContent = c.gate === "human"
    ? `You watch every step of this method while the expert budget lasts and decide when to take over: ` +
      `${count(c.attended)} of the ${count(c.env_steps)} steps so far. Once an actor's share of the budget is ` +
      "spent, nobody watches it; the run's summary counts it the same way."
    : `Steps you had to watch = the steps you flew + ${fmt(c.reaction_s, 2)} s to react at each handover (${reaction}), ` +
      `or only the steps you were away if you were called back sooner, at ${c.pace_hz} steps a second; the run's ` +
      "summary counts it the same way.";
}

function showBudget(c) {
  const b = c.budget, left = b.steps ? b.left / b.steps : 0;
  $("budget-bar").style.width = `${100 * left}%`;
  $("budget-bar").className = b.left === 0 ? "spent" : left < 0.2 ? "low" : "";
  $("budget-text").textContent = b.left > 0
    ? `${count(b.left)} of ${count(b.steps)} steps left · ${secs(b.left_s)} of flying at ${c.pace_hz} steps a second`
    : `spent: all ${count(b.steps)} steps are used, no actor asks for an expert any more (Space still takes one)`;
}

function spaceHint(msg, head) {
  if (msg.flying >= 0)
    return `<kbd>Space</kbd> gives actor ${msg.flying} back to the agent` +
      (msg.claimed ? "" : "; it also goes back by itself once the agent is sure again");
  if (head) return `an arrow key (or <kbd>Space</kbd>) takes actor ${head.actor}, which asked for you`;
  if (msg.watch >= 0) return `<kbd>Space</kbd> takes actor ${msg.watch} now; you fly it until you press Space again`;
  return "no actor has reported yet: Space does nothing until one does";
}

$("actors").addEventListener("click", (e) => {
  const actor = e.target.dataset && e.target.dataset.actor;
  if (actor !== undefined && state.ws) state.ws.send(JSON.stringify({ type: "watch", actor: Number(actor) }));
});

function onView(msg) {
  if (msg.scene) state.scenes[`${msg.actor}/${msg.episode}`] = msg.scene;
  state.view = msg;
  $("actor").textContent = msg.actor;
  $("step").textContent = `${msg.episode} · ${msg.step}`;
  $("ret").textContent = fmt(msg.ret, 1);
  $("source").textContent = msg.source;
  const lam = Math.min(msg.lam, 1e6), top = Math.max(msg.b, lam, 1e-9) * 1.5;
  $("b-bar").style.width = `${100 * Math.min(msg.b / top, 1)}%`;
  $("b-bar").classList.toggle("over", msg.b >= msg.lam);
  $("lam-mark").style.left = `${100 * Math.min(lam / top, 1)}%`;
  $("b-text").textContent = `b ${fmt(msg.b, 4)} · λ ${fmtLam(msg.lam)}`;
  if (!msg.frame) draw();
}

async function showFrame(blob) {
  const bitmap = await createImageBitmap(blob);
  const canvas = $("scene"), ctx = canvas.getContext("2d");
  ctx.drawImage(bitmap, 0, 0, canvas.width, canvas.height);
  bitmap.close();
}

// ---------------------------------------------------------------- LunarLander from obs + scene
const S = 30;  // pixels per world unit, as gymnasium renders it
const LANDER = [[-14, 17], [-17, 0], [-17, -10], [17, -10], [17, 0], [14, 17]];

function draw() {
  const v = state.view, canvas = $("scene"), ctx = canvas.getContext("2d");
  if (!v || !state.hello || !state.hello.env_id.startsWith("LunarLander")) return;
  const sc = state.scenes[`${v.actor}/${v.episode}`];
  const W = sc ? sc.world_w : 20, H = sc ? sc.world_h : 400 / 30;
  const padY = sc ? sc.helipad_y : H / 4, legDown = sc ? sc.leg_down : 0.6;
  const X = (x) => x * S, Y = (y) => canvas.height - y * S;
  const sky = ctx.createLinearGradient(0, 0, 0, canvas.height);
  sky.addColorStop(0, "#05070d"); sky.addColorStop(1, "#141a2b");
  ctx.fillStyle = sky; ctx.fillRect(0, 0, canvas.width, canvas.height);
  ctx.fillStyle = "#ffffff22";
  for (let i = 0; i < 40; i++) ctx.fillRect((i * 137) % 600, (i * 71) % 220, 1.5, 1.5);
  ctx.beginPath(); ctx.moveTo(0, canvas.height);
  if (sc) for (let i = 0; `ground_x${i}` in sc; i++) ctx.lineTo(X(sc[`ground_x${i}`]), Y(sc[`ground_y${i}`]));
  else { ctx.lineTo(0, Y(padY)); ctx.lineTo(canvas.width, Y(padY)); }
  ctx.lineTo(canvas.width, canvas.height); ctx.closePath();
  ctx.fillStyle = "#c9c4b8"; ctx.fill();
  const x1 = sc ? sc.helipad_x1 : W * 0.4, x2 = sc ? sc.helipad_x2 : W * 0.6;
  ctx.fillStyle = "#8f8a7e"; ctx.fillRect(X(x1), Y(padY), X(x2 - x1), 4);
  for (const fx of [x1, x2]) {
    ctx.strokeStyle = "#f0f0f0"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(X(fx), Y(padY)); ctx.lineTo(X(fx), Y(padY) - 50); ctx.stroke();
    ctx.fillStyle = "#f2c811"; ctx.beginPath();
    ctx.moveTo(X(fx), Y(padY) - 50); ctx.lineTo(X(fx), Y(padY) - 40); ctx.lineTo(X(fx) + 25, Y(padY) - 45);
    ctx.closePath(); ctx.fill();
  }
  const o = v.obs, px = o[0] * W / 2 + W / 2, py = o[1] * H / 2 + padY + legDown;
  const st = state.status, flying = st && st.flying === v.actor;
  const action = flying ? st.action : v.action;
  ctx.save(); ctx.translate(X(px), Y(py)); ctx.rotate(-o[4]);
  const flicker = 0.75 + 0.25 * Math.sin(performance.now() / 30);
  ctx.fillStyle = "#ff9d2e";
  if (action === 2) flame(ctx, [[-8, 10], [8, 10], [0, 10 + 32 * flicker]]);
  if (action === 1) flame(ctx, [[17, -3], [17, -11], [17 + 20 * flicker, -7]]);
  if (action === 3) flame(ctx, [[-17, -3], [-17, -11], [-17 - 20 * flicker, -7]]);
  for (const [side, contact] of [[-1, o[6] > 0.5], [1, o[7] > 0.5]]) {
    ctx.strokeStyle = contact ? "#3fb950" : "#a97bff"; ctx.lineWidth = 3;
    ctx.beginPath(); ctx.moveTo(side * 10, 8); ctx.lineTo(side * 22, 26); ctx.lineTo(side * 27, 26); ctx.stroke();
  }
  ctx.beginPath(); LANDER.forEach(([lx, ly], i) => (i ? ctx.lineTo(lx, -ly) : ctx.moveTo(lx, -ly)));
  ctx.closePath(); ctx.fillStyle = flying ? "#2f9e4a" : "#8066e6"; ctx.fill();
  ctx.strokeStyle = "#e6e0ff"; ctx.lineWidth = 1.5; ctx.stroke();
  ctx.fillStyle = "#cfe8ff"; ctx.beginPath(); ctx.arc(0, -8, 4, 0, 2 * Math.PI); ctx.fill();
  ctx.restore();
  ctx.fillStyle = "#e6edf3"; ctx.font = "12px ui-monospace, monospace";
  ctx.fillText(`vx ${fmt(o[2])}  vy ${fmt(o[3])}  angle ${fmt(o[4])}`, 10, 18);
}

function flame(ctx, pts) {
  ctx.beginPath(); pts.forEach(([fx, fy], i) => (i ? ctx.lineTo(fx, fy) : ctx.moveTo(fx, fy)));
  ctx.closePath(); ctx.fill();
}

// ---------------------------------------------------------------- the live panel
function onPanel(msg) {
  const pct = (x) => `${(100 * x).toFixed(1)} %`;
  const fb = Object.entries(msg.fallbacks).map(([k, n]) => `${k} ${n}`).join(", ") || "0";
  const lat = (p) => (p && p.n ? `${fmt(p.p50_ms, 1)} / ${fmt(p.p99_ms, 1)} ms` : "–");
  const learner = msg.learner || {};
  const items = [
    ["episodes", `${msg.episodes} (${msg.wins} won)`], ["env steps", learner.env_steps ?? "–"],
    ["expert share", pct(msg.expert_share)], ["last 50 episodes", pct(msg.recent_expert_share)],
    ["human answers", msg.human_answers], ["takeovers", msg.takeovers], ["fallbacks", fb],
    ["flights lost by the lease", msg.lease_ends_live, "lease_ends_live"],
    ["flights paused (page silent)", msg.lease_lapses, "lease_lapses"],
    ["greedy eval", learner.evaluations ? fmt(learner.last_eval, 1) : "none yet"],
    ["wait p50 / p99", lat(msg.wait)], ["key → env p50 / p99", lat(msg.key_to_env)],
    ["learner updates", learner.updates ?? "–"], ["weights", learner.weight_version ?? "–"],
  ];
  $("stats").innerHTML = items.map(([k, v, key]) =>
    `<div${key ? ` data-key="${key}"` : ""}><dt>${k}</dt><dd>${v}</dd></div>`).join("");
  plot(msg.returns);
}

function plot(points) {
  const canvas = $("plot"), ctx = canvas.getContext("2d"), w = canvas.width, h = canvas.height;
  ctx.clearRect(0, 0, w, h);
  ctx.fillStyle = "#8b949e"; ctx.font = "11px system-ui";
  if (!points.length) { ctx.fillText("no finished episodes yet", 12, h / 2); return; }
  const xs = points.map((p) => p[0]), ys = points.map((p) => p[1]);
  const x0 = Math.min(...xs), x1 = Math.max(...xs, x0 + 1), y0 = Math.min(...ys, -300), y1 = Math.max(...ys, 300);
  const X = (x) => 40 + (w - 50) * (x - x0) / (x1 - x0), Y = (y) => h - 18 - (h - 28) * (y - y0) / (y1 - y0);
  ctx.strokeStyle = "#30363d"; ctx.beginPath(); ctx.moveTo(40, Y(0)); ctx.lineTo(w - 10, Y(0)); ctx.stroke();
  ctx.setLineDash([4, 4]); ctx.strokeStyle = "#3fb950";
  ctx.beginPath(); ctx.moveTo(40, Y(200)); ctx.lineTo(w - 10, Y(200)); ctx.stroke(); ctx.setLineDash([]);
  ctx.fillText("200", 8, Y(200) + 4); ctx.fillText("0", 26, Y(0) + 4);
  ctx.fillText(`${x0} → ${x1} env steps`, w - 170, h - 4);
  ctx.fillStyle = "#58a6ff66";
  points.forEach(([x, y]) => ctx.fillRect(X(x) - 1, Y(y) - 1, 2, 2));
  ctx.strokeStyle = "#58a6ff"; ctx.lineWidth = 2; ctx.beginPath();
  let acc = 0;
  points.forEach(([x, y], i) => {
    acc += y - (i >= 20 ? points[i - 20][1] : 0);
    const avg = acc / Math.min(i + 1, 20);
    i ? ctx.lineTo(X(x), Y(avg)) : ctx.moveTo(X(x), Y(avg));
  });
  ctx.stroke(); ctx.lineWidth = 1;
}

connect();
