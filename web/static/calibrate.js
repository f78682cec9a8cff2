// Reaction-delay calibration on the teach page (REST: POST/PUT /api/sessions/{id}/calibration;
// docs/protocol.md, docs/studies.md). A marker rests left of a line; after a random foreperiod
// (from the server) it jumps across the line and the person presses Space. Each trial's delay is
// the key event's timeStamp minus the timestamp of the animation frame that first drew the jumped
// marker, both on this page's performance.now() clock (as the teach page's client_time); the
// page's frame counter stands in for frame ids. The server computes the delays and the estimate.
'use strict';
(() => {
  const ROOT = window.COACHLAB_ROOT || '';
  const sessionId = decodeURIComponent(location.pathname.split('/').filter(Boolean).pop());
  const $ = (id) => document.getElementById(id);
  const isStudy = document.body.dataset.study === '1';
  // A study's participant has the participant API (a study session's REST is researchers').
  const api = isStudy ? `${ROOT}/api/participant/calibration` : `${ROOT}/api/sessions/${encodeURIComponent(sessionId)}/calibration`;

  const panel = document.createElement('div');
  panel.id = 'calib';
  panel.hidden = true;
  panel.innerHTML = '<h3>Reaction test</h3>' +
    '<p id="calibmsg">When the dot jumps across the line, press <b>Space</b> as fast as you can. ' +
    'Wait for it: pressing early does not count.</p>' +
    '<canvas id="calibcanvas" width="600" height="160" aria-label="reaction test"></canvas>' +
    '<p><button id="calibstart">Start the reaction test</button> ' +
    '<button id="calibnew" hidden>New session with my delay</button> ' +
    '<button id="calibclose">Close</button></p><p id="calibresult" role="status"></p>';
  $('view').append(panel);
  const canvas = $('calibcanvas');
  const ctx = canvas.getContext('2d');
  if (!isStudy) {
    const open = document.createElement('button');
    open.id = 'calibopen';
    open.textContent = 'Reaction test';
    open.title = 'measure your reaction delay; a new session can credit your corrections with it';
    document.querySelector('.controls')?.append(open);
    open.addEventListener('click', () => show());
  }

  // phase: idle | starting | wait (foreperiod) | shown (stimulus on) | gap | uploading | done
  let phase = 'idle';
  let plan = null;
  let trials = [];
  let current = null;
  let frames = 0;
  let frameGaps = [];
  let lastTs = null;
  let missTimer = null;
  let result = null;
  let rafOn = false;
  let pausedSession = false;

  function draw(jumped) {
    const w = canvas.width, h = canvas.height, x0 = w / 2;
    ctx.fillStyle = '#fff';
    ctx.fillRect(0, 0, w, h);
    ctx.fillStyle = '#203040';
    ctx.fillRect(x0 - 2, 10, 4, h - 20);
    ctx.fillStyle = jumped ? '#d03030' : '#2a6ad0';
    ctx.beginPath();
    ctx.arc(jumped ? x0 + 120 : x0 - 120, h / 2, 22, 0, 2 * Math.PI);
    ctx.fill();
  }

  function tick(ts) {
    // One callback per frame the page draws: count frames, time them, turn the stimulus on.
    frames++;
    if (lastTs !== null) frameGaps.push(ts - lastTs);
    lastTs = ts;
    if (phase === 'wait' && current && ts >= current.start_time + current.foreperiod) {
      draw(true);
      current.shown_time = ts;  // this frame is the first to show it
      current.shown_frame = frames;
      phase = 'shown';
      missTimer = setTimeout(() => finishTrial(null), plan.response_window_ms);
    }
    if (rafOn) requestAnimationFrame(tick);
  }

  function median(xs) {
    if (!xs.length) return null;
    const s = xs.slice().sort((a, b) => a - b);
    const m = s.length >> 1;
    return s.length % 2 ? s[m] : (s[m - 1] + s[m]) / 2;
  }

  function show() {
    panel.hidden = false;
    $('calibresult').textContent = '';
    $('calibnew').hidden = true;
    $('calibstart').hidden = false;
    $('calibclose').hidden = isStudy;
    draw(false);
  }

  async function start() {
    if (phase !== 'idle' && phase !== 'done') return;
    phase = 'starting';
    $('calibstart').hidden = true;
    $('calibnew').hidden = true;
    $('calibresult').textContent = '';
    const body = isStudy ? {} : {n_trials: Number(panel.dataset.trials || 0) || null};
    const r = await fetch(api, {method: 'POST', headers: {'content-type': 'application/json'}, body: JSON.stringify(body)});
    if (!r.ok) {
      $('calibresult').textContent = (await r.json()).detail || 'could not start the test';
      phase = 'idle';
      $('calibstart').hidden = false;
      return;
    }
    plan = await r.json();
    // A free session keeps running underneath: pause it for the test (resumed afterwards).
    const st = window.coachlab?.state?.();
    if (!isStudy && st && !st.paused && window.coachlab.send?.({type: 'control', action: 'pause'})) pausedSession = true;
    trials = [];
    frames = 0;
    frameGaps = [];
    lastTs = null;
    rafOn = true;
    requestAnimationFrame(tick);
    nextTrial();
  }

  function nextTrial() {
    const i = trials.length;
    if (i >= plan.n_trials) { upload(); return; }
    draw(false);
    $('calibmsg').textContent = `Trial ${i + 1} of ${plan.n_trials}: wait for the dot to jump, then press Space.`;
    current = {i_trial: i, start_time: performance.now(), foreperiod: plan.foreperiods_ms[i],
      shown_time: null, press_time: null, shown_frame: null, press_frame: null};
    phase = 'wait';
  }

  function finishTrial(event) {
    clearTimeout(missTimer);
    const early = phase === 'wait';
    if (event) { current.press_time = event.timeStamp; current.press_frame = frames; }
    const {foreperiod, ...stamps} = current;
    trials.push(stamps);
    phase = 'gap';
    draw(false);
    $('calibmsg').textContent = early ? 'Too early — wait for the jump.' : event ? 'OK' : 'Missed — press Space when it jumps.';
    setTimeout(nextTrial, 800 + 400 * Math.random());
  }

  async function upload() {
    phase = 'uploading';
    rafOn = false;
    $('calibmsg').textContent = 'Saving…';
    const body = {calibration_id: plan.calibration_id, trials, frame_ms: median(frameGaps)};
    const r = await fetch(api, {method: 'PUT', headers: {'content-type': 'application/json'}, body: JSON.stringify(body)});
    const out = await r.json();
    phase = 'done';
    if (pausedSession) { window.coachlab.send?.({type: 'control', action: 'resume'}); pausedSession = false; }
    if (!r.ok) { $('calibresult').textContent = out.detail || 'could not save the test'; $('calibstart').hidden = false; return; }
    result = out;
    $('calibmsg').textContent = 'Done.';
    if (out.status !== 'done') {
      $('calibresult').textContent = `Only ${out.n_used} of ${out.n_trials} presses counted — please try again.`;
      $('calibstart').hidden = false;
    } else if (isStudy) {
      $('calibresult').textContent = 'Thank you — now practise teaching the robot.';
      setTimeout(() => { panel.hidden = true; }, 1500);
    } else {
      $('calibresult').textContent = `Your reaction delay: median ${(out.median_s * 1000).toFixed(0)} ms, ` +
        `spread ${(out.spread_s * 1000).toFixed(0)} ms (${out.n_used} of ${out.n_trials} trials).`;
      $('calibnew').hidden = false;
    }
    window.coachlabStudyTeach?.refresh?.();
  }

  async function newSession() {
    const hello = window.coachlab?.hello?.();
    const body = {calibration_id: result.calibration_id};
    if (hello) { body.task = hello.task; body.agent = hello.agent; }
    const r = await fetch(`${ROOT}/api/sessions`, {method: 'POST', headers: {'content-type': 'application/json'}, body: JSON.stringify(body)});
    const out = await r.json();
    if (!r.ok) { $('calibresult').textContent = out.detail || 'could not start a session'; return; }
    location.href = `${ROOT}/teach/${encodeURIComponent(out.session_id)}`;
  }

  // Capture phase, before the teach page's own Space (start an episode) and key handlers.
  window.addEventListener('keydown', (e) => {
    if (panel.hidden || !['wait', 'shown', 'gap', 'starting', 'uploading'].includes(phase)) return;
    if (e.key !== ' ' && e.code !== 'Space') return;
    e.preventDefault();
    e.stopImmediatePropagation();
    if (e.repeat) return;
    if (phase === 'wait' || phase === 'shown') finishTrial(e);
  }, true);
  window.addEventListener('keyup', (e) => {
    if (!panel.hidden && (e.key === ' ' || e.code === 'Space') && phase !== 'idle' && phase !== 'done') {
      e.preventDefault();
      e.stopImmediatePropagation();
    }
  }, true);
  $('calibstart').addEventListener('click', (e) => { e.target.blur(); start(); });
  $('calibnew').addEventListener('click', newSession);
  $('calibclose').addEventListener('click', () => { if (phase === 'idle' || phase === 'done') panel.hidden = true; });

  window.coachlabCalibration = {
    show,
    state: () => ({phase, i_trial: current ? current.i_trial : null, shown_time: current ? current.shown_time : null, n_done: trials.length}),
    result: () => result,
    isOpen: () => !panel.hidden,
  };
})();
