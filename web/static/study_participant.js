// coachlab participant flow: consent -> practice -> conditions (teach page) -> questionnaires ->
// thanks. The server keeps the step, so a reload resumes; the invite token arrives in the URL
// (/p/<token>, which also sets a cookie) or, on /study, from that cookie alone.
'use strict';

const $ = (id) => document.getElementById(id);
const parts = location.pathname.split('/').filter(Boolean);
const token = parts[0] === 'p' && parts[1] ? decodeURIComponent(parts[1]) : null;
let shownStep = null;
let state = null;
window.coachlabFlow = {state: () => state};

function esc(s) { return String(s ?? '').replace(/[&<>"']/g, (c) => ({'&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;'}[c])); }

async function api(path, body) {
  const headers = {};
  if (token) headers['x-participant-token'] = token;
  const opts = {headers};
  if (body !== undefined) { opts.method = 'POST'; headers['content-type'] = 'application/json'; opts.body = JSON.stringify(body); }
  const r = await fetch(path, opts);
  const data = await r.json().catch(() => ({}));
  if (!r.ok) { const e = new Error(data.detail || r.statusText); e.status = r.status; throw e; }
  return data;
}

function say(text) { $('message').textContent = text || ''; }

function fatal(e) {
  $('content').innerHTML = `<p class="fatal">${esc(e.message)}</p>`;
  $('progress').textContent = '';
  if (e.status === 404 || e.status === 401) $('withdraw').hidden = true;
}

async function refresh(force = false) {
  try {
    state = await api('/api/participant');
  } catch (e) { fatal(e); return; }
  $('studyname').textContent = state.study.name;
  document.title = `coachlab — ${state.study.name}`;
  const key = `${state.i_step}`;
  if (!force && key === shownStep) { updateTeaching(); return; }
  shownStep = key;
  say('');
  render();
}

function partLabel(s) {
  return s.kind === 'practice' ? 'Practice' : `Part ${s.position + 1} of ${state.n_conditions}`;
}

function render() {
  const s = state.step;
  $('progress').textContent = `Step ${state.i_step + 1} of ${state.n_steps}`;
  const c = $('content');
  if (s.kind === 'consent') {
    c.innerHTML = `<h2>Consent</h2><div class="consent">${esc(state.consent).replace(/\n/g, '<br>')}</div>
      <label class="agree"><input type="checkbox" id="agree"> I have read the above and agree to take part.</label>
      <button id="next" disabled>Continue</button>`;
    $('agree').addEventListener('change', (e) => { $('next').disabled = !e.target.checked; });
    $('next').addEventListener('click', () => act(() => api('/api/participant/consent', {agree: true})));
  } else if (s.kind === 'practice' || s.kind === 'condition') {
    const t = state.teaching;
    const budget = t.episodes ? `${t.episodes} episodes` : `${t.minutes} minutes`;
    const how = t.mode === 'teleop' ? 'drive the robot yourself with the arrow keys' : 'correct the robot with the arrow keys while it learns';
    c.innerHTML = `<h2>${partLabel(s)}</h2>
      <p>You will ${how} for ${budget}.</p>
      ${t.instructions ? `<div class="instructions">${esc(t.instructions).replace(/\n/g, '<br>')}</div>` : ''}
      <p id="teachstate"></p>
      <button id="start">${t.session_id ? 'Resume' : 'Start'}</button>
      <button id="next" hidden>Continue</button>
      ${t.is_skippable ? '<button id="skip" class="link">Skip the practice</button>' : ''}`;
    $('start').addEventListener('click', startTeaching);
    $('next').addEventListener('click', () => act(() => api('/api/participant/advance', {})));
    $('skip')?.addEventListener('click', () => act(() => api('/api/participant/advance', {skip: true})));
    updateTeaching();
  } else if (s.kind === 'questionnaire') {
    renderQuestionnaire(c, state.questionnaire, s);
  } else {
    c.innerHTML = `<h2>Done</h2><p class="thanks">${esc(state.thanks)}</p>
      ${state.completion_code ? `<p>Your completion code: <code id="code">${esc(state.completion_code)}</code></p>` : ''}`;
    $('progress').textContent = 'Finished';
  }
}

function updateTeaching() {
  const t = state?.teaching;
  if (!t || !$('teachstate')) return;
  const left = t.minutes ? Math.max(0, t.minutes * 60 - t.elapsed) : null;
  $('teachstate').textContent = t.is_complete ? 'Done — you can continue.'
    : t.session_id ? (t.episodes ? `${t.episodes_done} of ${t.episodes} episodes done.` : `${Math.ceil(left / 60)} min left.`) : '';
  $('next').hidden = !t.is_complete;
  $('start').hidden = t.is_complete;
}

async function startTeaching() {
  try {
    const r = await api('/api/participant/start', {});
    location.href = r.teach_url;
  } catch (e) { say(e.message); }
}

async function act(fn) {
  try { state = await fn(); shownStep = null; await refresh(true); } catch (e) { say(e.message); }
}

function renderQuestionnaire(c, q, s) {
  const after = s.condition ? `<p class="sub">About ${s.position >= 0 ? `part ${s.position + 1}` : 'the practice'} you just finished.</p>` : '';
  const items = q.items.map((it, n) => {
    const id = `q_${it.id}`;
    let input;
    if (it.type === 'likert') {
      const opts = [];
      for (let v = 1; v <= it.scale; v++) opts.push(`<label class="pt"><input type="radio" name="${id}" value="${v}"><span>${v}</span></label>`);
      input = `<div class="likert"><span class="lo">${esc(it.low_label)}</span>${opts.join('')}<span class="hi">${esc(it.high_label)}</span></div>`;
    } else if (it.type === 'slider') {
      input = `<div class="slider"><span class="lo">${esc(it.low_label)}</span>
        <input type="range" id="${id}" min="${it.min}" max="${it.max}" step="${it.step}" value="${(it.min + it.max) / 2}" data-touched="">
        <span class="hi">${esc(it.high_label)}</span> <output id="${id}_out">not set</output></div>`;
    } else {
      input = `<textarea id="${id}" maxlength="${it.max_length}" rows="3"></textarea>`;
    }
    return `<fieldset class="item" data-item="${esc(it.id)}"><legend>${n + 1}. ${esc(it.text)}${it.is_required && it.type === 'text' ? '' : ''}</legend>${input}</fieldset>`;
  }).join('');
  c.innerHTML = `<h2>${esc(q.title)}</h2>${after}<form id="qform">${items}<button type="submit">Submit</button></form>`;
  for (const r of c.querySelectorAll('input[type=range]')) {
    r.addEventListener('input', () => { r.dataset.touched = '1'; $(`${r.id}_out`).textContent = r.value; });
  }
  $('qform').addEventListener('submit', (ev) => {
    ev.preventDefault();
    const answers = {};
    for (const it of q.items) {
      const id = `q_${it.id}`;
      if (it.type === 'likert') {
        const v = c.querySelector(`input[name="${id}"]:checked`);
        if (v) answers[it.id] = Number(v.value);
      } else if (it.type === 'slider') {
        const el = $(id);
        if (el.dataset.touched) answers[it.id] = Number(el.value);
      } else {
        const v = $(id).value;
        if (v.trim()) answers[it.id] = v;
      }
    }
    const missing = q.items.filter((it) => (it.is_required || q.kind !== 'custom') && !(it.id in answers));
    if (missing.length) { say(`Please answer: ${missing.map((it) => q.items.indexOf(it) + 1).join(', ')}`); return; }
    act(() => api('/api/participant/questionnaire', {questionnaire: q.name, answers}));
  });
}

$('withdraw').addEventListener('click', async () => {
  if (!confirm('Withdraw from the study? Everything recorded about you will be deleted. This cannot be undone.')) return;
  try {
    const r = await api('/api/participant/withdraw', {confirm: true});
    $('content').innerHTML = `<p class="thanks" id="withdrawn">${esc(r.message)}</p>`;
    $('progress').textContent = '';
    $('withdraw').hidden = true;
    clearInterval(timer);
  } catch (e) { say(e.message); }
});

const timer = setInterval(() => refresh(false), 3000);
refresh(true);
