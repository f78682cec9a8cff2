// coachlab teach page: websocket client, key capture, 3-D (viser iframe) or 2-D canvas view,
// learning curve. Protocol: docs/protocol.md (server/protocol.py).
'use strict';

const PROTOCOL = 2;
// The app's path prefix behind a reverse proxy (defined by the server in every page).
const ROOT = window.COACHLAB_ROOT || '';
const sessionId = decodeURIComponent(location.pathname.split('/').filter(Boolean).pop());
const $ = (id) => document.getElementById(id);
const iframe = $('viser');
const canvas = $('canvas2d');
const ctx = canvas.getContext('2d');

let ws = null;
let hello = null;
let lastFrameId = null;
let lastState = null;
let costs = [];
let held = new Set();          // keys this page holds down (key-repeat suppression)
let retryMs = 500;
let pingTimer = null;
let use3d = false;
let viewBounds = null;
let nFramesSeen = 0;
let flashTimer = null;
// Keys are safe only once the server says they are stored: sent -> acked (seq) -> stored.
let nUnacked = 0;              // key messages sent on this connection, not yet acknowledged
let unstored = [];             // seq of acknowledged keys not yet stored
let nUnconfirmed = 0;          // keys whose fate a dropped connection hid
let nLost = 0;                 // keys the server reported it could not store
let maxUnsaved = 0;            // most keys ever waiting at once (for tests and diagnostics)
window.coachlab = {
  frames: () => nFramesSeen, costs: () => costs, state: () => lastState, held: () => [...held],
  unsaved: () => nUnacked + unstored.length + nUnconfirmed, lost: () => nLost,
  maxUnsaved: () => maxUnsaved,
};

function showSaved() {
  const el = $('saved');
  if (!el) return;
  const pending = nUnacked + unstored.length;
  maxUnsaved = Math.max(maxUnsaved, pending);
  if (nLost) { el.className = 'saved lost'; el.textContent = `${nLost} keys not saved`; }
  else if (nUnconfirmed) { el.className = 'saved pending'; el.textContent = `${nUnconfirmed} keys sent as the connection dropped may not be saved`; }
  else if (pending) { el.className = 'saved pending'; el.textContent = `saving ${pending} keys…`; }
  else { el.className = 'saved ok'; el.textContent = 'all keys saved'; }
}

// Study sessions (/study/teach/...): the server puts the block's settings on <body>. The page
// is blinded (no task/agent/phase names), starts each episode with Space and a 3-2-1, and
// hides what the block turns off (3-D view, cost curve, Pause/Restart).
const study = document.body.dataset.study === '1' ? {
  view: document.body.dataset.view || '3d',
  curve: document.body.dataset.curve !== '0',
  pause: document.body.dataset.pause === '1',
  countdown: Number(document.body.dataset.countdown || 3),
  keys: JSON.parse(document.body.dataset.keys || '{}'),
} : null;
let countdownLeft = 0;
let countdownTimer = null;
let userPaused = false;
let isHidden = false;
window.coachlab.study = study;
window.coachlab.send = (msg) => send(msg);  // for calibrate.js (pause during the reaction test)
window.coachlab.hello = () => hello;
window.coachlab.countdown = () => countdownLeft;

function setConn(kind, text) {
  const el = $('conn');
  el.className = 'conn ' + kind;
  el.textContent = text;
}

function send(msg) {
  if (ws && ws.readyState === WebSocket.OPEN) {
    ws.send(JSON.stringify(msg));
    if (msg.type === 'key') { nUnacked++; showSaved(); }
    return true;
  }
  return false;
}

function connect() {
  if (isHidden) return;  // a study tab in the background stays disconnected (its clock stops)
  const proto = location.protocol === 'https:' ? 'wss:' : 'ws:';
  ws = new WebSocket(`${proto}//${location.host}${ROOT}/ws/teach/${encodeURIComponent(sessionId)}`);
  setConn('connecting', 'connecting');
  ws.onopen = () => {
    retryMs = 500;
    setConn('open', 'connected');
    clearInterval(pingTimer);
    pingTimer = setInterval(() => send({type: 'ping', client_time: performance.now()}), 1000);
  };
  ws.onmessage = (ev) => {
    let msg;
    try { msg = JSON.parse(ev.data); } catch (e) { return; }
    handlers[msg.type]?.(msg);
  };
  ws.onclose = (ev) => {
    clearInterval(pingTimer);
    nUnconfirmed += nUnacked;  // their acks went down with the connection
    nUnacked = 0;
    showSaved();
    if (ev.code === 4404) { setConn('closed', 'no such session'); $('status').textContent = 'This session does not exist (or has ended).'; return; }
    setConn('closed', isHidden ? 'paused (tab in the background)' : `disconnected (${ev.code}) — retrying`);
    releaseAll(false);
    stopCountdown();
    setTimeout(connect, retryMs);
    retryMs = Math.min(retryMs * 2, 5000);
  };
}

const handlers = {
  hello(msg) {
    if (msg.protocol !== PROTOCOL) {
      $('status').textContent = `Server speaks protocol ${msg.protocol}, this page ${PROTOCOL}: please reload.`;
    }
    hello = msg;
    unstored = unstored.filter((seq) => seq > msg.stored_seq);
    showSaved();
    costs = msg.costs.slice();
    if (!study) $('title').textContent = `${msg.task} · ${msg.agent}`;
    buildKeys(msg.keymap);
    drawCurve();
    setupView(msg);
  },
  state(msg) {
    lastState = msg;
    lastFrameId = msg.frame_id;
    nFramesSeen++;
    $('episode').textContent = msg.episode + 1;
    $('step').textContent = msg.step;
    $('cost').textContent = msg.cost_so_far.toFixed(2);
    $('ncorr').textContent = msg.n_corrections;
    if (!study) {
      $('mode').textContent = msg.mode;
      $('phase').textContent = msg.phase;
    }
    $('modesel').value = msg.mode;
    $('speed').value = String(msg.speed);
    $('pause').textContent = msg.paused ? 'Resume' : 'Pause';
    $('held').textContent = msg.held.length ? msg.held.join(' ') : 'none';
    if (msg.h.some((v) => v !== 0)) flash('h = ' + msg.h.map((v) => (v > 0 ? '+' : '') + v).join(', '));
    const overlay = $('overlay');
    overlay.hidden = !(msg.paused || msg.finished);
    if (study) {
      if (!msg.paused) { userPaused = false; stopCountdown(); }
      studyOverlayUpdate();
    } else {
      overlay.textContent = msg.finished ? 'finished — thank you!' : 'paused';
    }
    if (!use3d) drawScene(msg);
  },
  frame(msg) {
    frameImage.src = msg.image;  // drawn once decoded (the load listener)
  },
  episode_end(msg) {
    costs.push(msg.cost);
    drawCurve();
    $('status').textContent = study
      ? `Episode ${msg.episode + 1} finished${study.curve ? ` (cost ${msg.cost.toFixed(2)}, lower is better)` : ''}: ${msg.n_feedback} corrections.`
      : `Episode ${msg.episode + 1}: cost ${msg.cost.toFixed(2)} (${msg.reason}, ${msg.n_feedback} corrections)`;
  },
  feedback_ack(msg) {
    nUnacked = Math.max(0, nUnacked - 1);
    unstored.push(msg.seq);
    showSaved();
    if (msg.action === 'down' && !msg.applied && msg.reason && msg.reason !== 'repeat') {
      // A study page does not name the learner's phase (ps_phase would tell the condition).
      const why = !study ? msg.reason.replace('_', ' ')
        : msg.reason === 'paused' ? 'the episode has not started (press Space)'
          : msg.reason === 'finished' ? 'this part is over' : 'the robot is not taking corrections right now';
      $('status').textContent = `Key not used: ${why}`;
    }
  },
  stored(msg) {
    const failed = new Set(msg.failed);
    nLost += unstored.filter((seq) => failed.has(seq)).length;
    unstored = unstored.filter((seq) => seq > msg.seq);
    showSaved();
  },
  pong(msg) { $('latency').textContent = `${(performance.now() - msg.client_time).toFixed(0)} ms`; },
  error(msg) { $('status').textContent = `Server: ${msg.message} (${msg.code})`; },
};

function flash(text) {
  $('hflash').textContent = text;
  clearTimeout(flashTimer);
  flashTimer = setTimeout(() => { $('hflash').textContent = ''; }, 400);
}

// ---------------------------------------------------------------- study pace

function studyPace() { return window.coachlabStudyTeach?.state()?.teaching?.state; }

function studyOverlay(msg) {
  if (msg.finished || studyPace() === 'stopped') return 'Done — press Continue at the top.';
  if (countdownLeft) return String(countdownLeft);
  if (userPaused) return 'Paused — press Space to go on';
  return 'Ready — press Space to start';
}

function studyOverlayUpdate() {
  const msg = lastState;
  if (!msg) return;
  const overlay = $('overlay');
  overlay.hidden = !(msg.paused || msg.finished) && !countdownLeft;
  overlay.textContent = studyOverlay(msg);
  overlay.dataset.kind = msg.finished || studyPace() === 'stopped' ? 'done' : countdownLeft ? 'countdown' : userPaused ? 'paused' : 'ready';
}
window.coachlab.refreshOverlay = () => { if (study && !countdownTimer) studyOverlayUpdate(); };

function stopCountdown() {
  clearInterval(countdownTimer);
  countdownTimer = null;
  countdownLeft = 0;
}

function startEpisode() {
  // Space while waiting: count down, then ask the server to go (the only resume it accepts).
  if (!lastState || !lastState.paused || lastState.finished || countdownTimer || studyPace() === 'stopped') return;
  if (window.coachlabCalibration?.isOpen()) return;  // Space belongs to the reaction test
  const go = () => { stopCountdown(); send({type: 'control', action: 'resume'}); };
  if (study.countdown <= 0) { go(); return; }
  countdownLeft = study.countdown;
  const overlay = $('overlay');
  overlay.hidden = false;
  overlay.dataset.kind = 'countdown';
  overlay.textContent = String(countdownLeft);
  countdownTimer = setInterval(() => {
    countdownLeft -= 1;
    if (countdownLeft <= 0) { go(); return; }
    overlay.textContent = String(countdownLeft);
  }, 1000);
}

if (study) {
  window.addEventListener('keydown', (e) => {
    if (e.key !== ' ' && e.code !== 'Space') return;
    e.preventDefault();
    if (!e.repeat) startEpisode();
  }, true);
  // Leaving the tab disconnects: the session pauses, so the clock stops; coming back shows Ready.
  document.addEventListener('visibilitychange', () => {
    isHidden = document.visibilityState === 'hidden';
    if (isHidden) { releaseAll(true); stopCountdown(); if (ws) ws.close(1000, 'tab hidden'); }
    else if (!ws || ws.readyState === WebSocket.CLOSED) { retryMs = 500; connect(); }
  });
}

// ---------------------------------------------------------------- keys

function keyNames() { return hello ? hello.keymap.map((b) => b.key) : []; }

function press(key) {
  if (held.has(key)) return;          // suppress repeats: one "down" per physical press
  held.add(key);
  send({type: 'key', key, action: 'down', client_time: performance.now(), frame_id: lastFrameId});
  markButton(key, true);
}

function release(key) {
  if (!held.has(key)) return;
  held.delete(key);
  send({type: 'key', key, action: 'up', client_time: performance.now(), frame_id: lastFrameId});
  markButton(key, false);
}

function releaseAll(notify = true) {
  for (const key of [...held]) { if (notify) release(key); else { held.delete(key); markButton(key, false); } }
}

window.addEventListener('keydown', (e) => {
  if (!keyNames().includes(e.key)) return;
  if (e.target instanceof HTMLSelectElement || e.target instanceof HTMLInputElement) e.target.blur();
  e.preventDefault();
  if (e.repeat) return;
  press(e.key);
}, true);

window.addEventListener('keyup', (e) => {
  if (!keyNames().includes(e.key)) return;
  e.preventDefault();
  release(e.key);
}, true);

// The viser iframe takes focus on a click (to orbit) and would then eat the arrow keys (its
// camera uses them). Hand focus back to the page right away; dragging still orbits.
window.addEventListener('blur', () => {
  releaseAll(true);
  setTimeout(() => { iframe.blur(); window.focus(); document.body.focus(); }, 0);
});
iframe.addEventListener('load', () => { iframe.dataset.loaded = '1'; });

function markButton(key, isDown) {
  const b = document.querySelector(`#keys button[data-key="${CSS.escape(key)}"]`);
  if (b) b.classList.toggle('down', isDown);
}

const ARROWS = {ArrowLeft: '←', ArrowRight: '→', ArrowUp: '↑', ArrowDown: '↓'};

function buildKeys(keymap) {
  const box = $('keys');
  box.replaceChildren();
  for (const b of keymap) {
    const btn = document.createElement('button');
    btn.dataset.key = b.key;
    btn.textContent = ARROWS[b.key] || b.key;
    btn.title = b.label;
    btn.addEventListener('pointerdown', (e) => {
      e.preventDefault();
      press(b.key);
      try { btn.setPointerCapture(e.pointerId); } catch (err) { /* synthetic or stale pointer */ }
    });
    for (const ev of ['pointerup', 'pointercancel', 'lostpointercapture']) {
      btn.addEventListener(ev, () => release(b.key));
    }
    box.append(btn);
  }
  const label = (b) => (study && study.keys[b.key]) || b.label;
  for (const btn of box.children) btn.title = label(keymap.find((b) => b.key === btn.dataset.key));
  const help = $('help');
  help.replaceChildren();
  for (const b of keymap) {
    const row = document.createElement('div');
    const key = document.createElement('b');
    key.textContent = ARROWS[b.key] || b.key;
    row.append(key, ' ', label(b));
    help.append(row);
  }
  if (study) {
    const space = document.createElement('div');
    space.innerHTML = '<b>Space</b> start the next episode';
    help.append(space);
  }
}

// ---------------------------------------------------------------- controls

$('pause').addEventListener('click', () => {
  if (study) { if (lastState?.paused) startEpisode(); else { userPaused = true; send({type: 'control', action: 'pause'}); } return; }
  send({type: 'control', action: lastState?.paused ? 'resume' : 'pause'});
});
$('reset').addEventListener('click', () => send({type: 'control', action: 'reset'}));
$('end').addEventListener('click', () => send({type: 'control', action: 'end_episode'}));
$('speed').addEventListener('change', (e) => { send({type: 'control', action: 'speed', value: Number(e.target.value)}); e.target.blur(); });
$('modesel').addEventListener('change', (e) => { send({type: 'control', action: 'mode', value: e.target.value}); e.target.blur(); });
$('toggleview').addEventListener('click', () => showView(!use3d && !!hello?.view_path));
for (const b of document.querySelectorAll('.controls button')) b.addEventListener('click', () => b.blur());

// ---------------------------------------------------------------- views

function setupView(msg) {
  if (!msg.view_path || (study && study.view === '2d')) { showView(false); return; }
  // Same origin as the page: the app forwards the view (and its websocket) to viser.
  const url = `${ROOT}/${msg.view_path}`;
  if (iframe.dataset.src !== url) {
    iframe.dataset.src = url;
    iframe.dataset.loaded = '';
    iframe.src = url;
    // If the 3-D view does not load (viser down, port blocked), fall back to the canvas.
    setTimeout(() => { if (!iframe.dataset.loaded) showView(false); }, 4000);
  }
  showView(true);
}

function showView(want3d) {
  use3d = want3d;
  iframe.hidden = !want3d;
  canvas.hidden = want3d;
  $('toggleview').textContent = want3d ? '2-D view' : '3-D view';
  $('toggleview').disabled = !hello?.view_path || (study && study.view === '2d');
  if (!want3d && lastState) drawScene(lastState);
}

function quatRotate(q, v) {
  const [w, x, y, z] = q;
  const [vx, vy, vz] = v;
  // v' = v + 2w (u × v) + 2 u × (u × v), u = (x, y, z)
  const cx = y * vz - z * vy, cy = z * vx - x * vz, cz = x * vy - y * vx;
  const dx = y * cz - z * cy, dy = z * cx - x * cz, dz = x * cy - y * cx;
  return [vx + 2 * (w * cx + dx), vy + 2 * (w * cy + dy), vz + 2 * (w * cz + dz)];
}

function hull(points) {
  const p = points.slice().sort((a, b) => a[0] - b[0] || a[1] - b[1]);
  const cross = (o, a, b) => (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
  const lower = [], upper = [];
  for (const q of p) { while (lower.length >= 2 && cross(lower[lower.length - 2], lower[lower.length - 1], q) <= 0) lower.pop(); lower.push(q); }
  for (const q of p.reverse()) { while (upper.length >= 2 && cross(upper[upper.length - 2], upper[upper.length - 1], q) <= 0) upper.pop(); upper.push(q); }
  return lower.slice(0, -1).concat(upper.slice(0, -1));
}

function bodyOutline(body, pose) {
  // Side view: world x to the right, z up (the camera looks along +y).
  if (body.shape === 'sphere') return {circle: [pose.position[0], pose.position[2], body.size[0]]};
  const [a, b, c] = body.shape === 'box' ? body.size.map((s) => s / 2) : [body.size[0], body.size[0], body.size[1] / 2];
  const pts = [];
  for (const sx of [-a, a]) for (const sy of [-b, b]) for (const sz of [-c, c]) {
    const r = quatRotate(pose.wxyz, [sx, sy, sz]);
    pts.push([pose.position[0] + r[0], pose.position[2] + r[2]]);
  }
  return {poly: hull(pts)};
}

// Tasks without a 3-D scene that render themselves (hello.frames, e.g. gym: tasks) send JPEG
// pictures in `frame` messages (at most 15 a second); the newest one is drawn.
const frameImage = new Image();
frameImage.addEventListener('load', () => { if (!use3d && lastState) drawScene(lastState); });

function drawFrame(w, h) {
  ctx.fillStyle = '#fafafa';
  ctx.fillRect(0, 0, w, h);
  if (frameImage.complete && frameImage.naturalWidth) {
    const s = Math.min(w / frameImage.naturalWidth, h / frameImage.naturalHeight);
    const iw = frameImage.naturalWidth * s, ih = frameImage.naturalHeight * s;
    ctx.drawImage(frameImage, (w - iw) / 2, (h - ih) / 2, iw, ih);
  }
}

function drawScene(msg) {
  if (!hello) return;
  const w = canvas.width = canvas.clientWidth || 900;
  const h = canvas.height = canvas.clientHeight || 480;
  if (hello.frames) {
    drawFrame(w, h);
    drawLabel(msg);
    return;
  }
  if (!viewBounds) {
    let x0 = Infinity, x1 = -Infinity, z0 = Infinity, z1 = -Infinity;
    for (const body of hello.bodies) {
      const pose = msg.poses[body.name];
      if (!pose) continue;
      const ext = Math.max(...body.size);
      x0 = Math.min(x0, pose.position[0] - ext / 2); x1 = Math.max(x1, pose.position[0] + ext / 2);
      z0 = Math.min(z0, pose.position[2] - ext / 2); z1 = Math.max(z1, pose.position[2] + ext / 2);
    }
    const pad = 0.15 * Math.max(x1 - x0, z1 - z0, 0.1);
    viewBounds = [x0 - pad, x1 + pad, z0 - pad, z1 + pad];
  }
  const [x0, x1, z0, z1] = viewBounds;
  const s = Math.min(w / (x1 - x0), h / (z1 - z0));
  const ox = (w - s * (x1 - x0)) / 2, oz = (h - s * (z1 - z0)) / 2;
  const X = (x) => ox + (x - x0) * s;
  const Z = (z) => h - oz - (z - z0) * s;
  ctx.clearRect(0, 0, w, h);
  ctx.fillStyle = '#fafafa';
  ctx.fillRect(0, 0, w, h);
  for (const body of hello.bodies) {
    const pose = msg.poses[body.name];
    if (!pose) continue;
    ctx.fillStyle = `rgb(${body.color.join(',')})`;
    const o = bodyOutline(body, pose);
    ctx.beginPath();
    if (o.circle) ctx.arc(X(o.circle[0]), Z(o.circle[1]), o.circle[2] * s, 0, 2 * Math.PI);
    else o.poly.forEach(([x, z], i) => (i ? ctx.lineTo(X(x), Z(z)) : ctx.moveTo(X(x), Z(z))));
    ctx.closePath();
    ctx.fill();
  }
  drawLabel(msg);
}

function drawLabel(msg) {
  ctx.fillStyle = '#333';
  ctx.font = '14px system-ui';
  const act = msg.action.map((v, i) => `${hello.action_names[i]} ${v.toFixed(2)}`).join('  ');
  ctx.fillText(study ? `episode ${msg.episode + 1}` : `episode ${msg.episode + 1}  step ${msg.step}  ${act}`, 10, 20);
}

function drawCurve() {
  const c = $('curve');
  const g = c.getContext('2d');
  const w = c.width = c.clientWidth || 360;
  const h = c.height = c.clientHeight || 200;
  g.clearRect(0, 0, w, h);
  g.fillStyle = '#666';
  g.font = '11px system-ui';
  if (!costs.length) { g.fillText('no episodes yet', 10, h / 2); return; }
  const lo = Math.min(...costs), hi = Math.max(...costs);
  const span = hi - lo || 1;
  const px = (i) => 30 + (costs.length === 1 ? 0 : (i / (costs.length - 1)) * (w - 40));
  const py = (v) => 10 + (1 - (v - lo) / span) * (h - 30);
  g.strokeStyle = '#2a6ad0';
  g.lineWidth = 2;
  g.beginPath();
  costs.forEach((v, i) => (i ? g.lineTo(px(i), py(v)) : g.moveTo(px(i), py(v))));
  g.stroke();
  g.fillStyle = '#2a6ad0';
  costs.forEach((v, i) => g.fillRect(px(i) - 2, py(v) - 2, 4, 4));
  g.fillStyle = '#666';
  g.fillText(hi.toFixed(1), 2, 12);
  g.fillText(lo.toFixed(1), 2, h - 20);
  g.fillText(`episode ${costs.length}`, w - 70, h - 5);
}

window.addEventListener('resize', () => { drawCurve(); if (!use3d && lastState) drawScene(lastState); });
document.body.focus();
connect();
