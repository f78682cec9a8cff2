// coachlab participant flow: consent -> practice -> conditions (teach page) -> questionnaires ->
// thanks. The server keeps the step, so a reload resumes; the invite token arrives in the URL
// (/p/<token>, which also sets a cookie) or, on /study, from that cookie alone.
'use strict';
// The app's path prefix behind a reverse proxy (the server defines it in every page).
const APP_ROOT = window.COACHLAB_ROOT || '';

const $ = (id) => document.getElementById(id);
const parts = location.pathname.slice(APP_ROOT.length).split('/').filter(Boolean);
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
  $('studyname').textContent = e.status === 403 ? 'This study is closed' : 'This link is not valid';
  $('content').innerHTML = `<p class="fatal">${esc(e.message)}</p>`;
  $('progress').textContent = '';
  if (e.status === 404 || e.status === 401) $('withdraw').hidden = true;
}

async function refresh(force = false) {
  try {
    state = await api(APP_ROOT + '/api/participant');
  } catch (e) { fatal(e); return; }
  $('studyname').textContent = state.study.title;
  document.title = state.study.title;
  const key = `${state.i_step}`;
  if (!force && key === shownStep) { updateTeaching(); return; }
  shownStep = key;
  say('');
  render();
}

const plural = (n, w) => `${n} ${w}${n === 1 ? '' : 's'}`;
const ARROWS = {ArrowLeft: '←', ArrowRight: '→', ArrowUp: '↑', ArrowDown: '↓'};
const para = (text) => esc(text).replace(/\n/g, '<br>');

function render() {
  const s = state.step;
  $('progress').textContent = `Step ${state.i_step + 1} of ${state.n_steps}`;
  const c = $('content');
  if (s.kind === 'consent') {
    c.innerHTML = `<h2>Consent</h2><div class="consent">${esc(state.consent).replace(/\n/g, '<br>')}</div>
      <label class="agree"><input type="checkbox" id="agree"> I have read the above and agree to take part.</label>
      <button id="next" disabled>Continue</button>`;
    $('agree').addEventListener('change', (e) => { $('next').disabled = !e.target.checked; });
    $('next').addEventListener('click', () => act(() => api(APP_ROOT + '/api/participant/consent', {agree: true})));
  } else if (s.kind === 'practice' || s.kind === 'condition') {
    const t = state.teaching;
    const minutes = t.minutes ? plural(t.minutes, 'minute') : null;
    const budget = t.episodes ? plural(t.episodes, 'episode') + (t.min_minutes ? ` (at least ${plural(t.min_minutes, 'minute')})` : '') : minutes;
    const how = t.mode === 'teleop' ? 'drive the robot yourself with the arrow keys' : 'correct the robot with the arrow keys while it learns';
    const keys = Object.entries(t.key_labels).map(([k, v]) => `<li><b>${esc(ARROWS[k] || k)}</b> ${esc(v)}</li>`).join('');
    const isFirst = s.kind === 'practice' || !state.has_practice && s.position === 0;
    c.innerHTML = `<h2>${esc(t.label)}</h2>
      <p>You will ${how} for ${budget}. Each episode starts when you press <b>Space</b>${t.countdown ? `, after a ${plural(t.countdown, 'second')} countdown` : ''}.
      ${t.minutes ? 'The time only counts while an episode runs on this page.' : ''}</p>
      ${t.task_instructions ? (isFirst ? `<div class="instructions" id="taskinstructions">${para(t.task_instructions)}</div>`
        : `<details><summary>How it works</summary><div class="instructions" id="taskinstructions">${para(t.task_instructions)}</div></details>`) : ''}
      ${keys ? `<ul class="keylegend">${keys}<li><b>Space</b> start the next episode</li></ul>` : ''}
      ${t.instructions ? `<div class="instructions">${para(t.instructions)}</div>` : ''}
      <p id="teachstate"></p>
      <button id="start">${t.session_id ? 'Resume' : 'Start'}</button>
      <button id="next" hidden>Continue</button>
      ${t.is_skippable ? '<button id="skip" class="link">Skip the practice</button>' : ''}`;
    $('start').addEventListener('click', startTeaching);
    $('next').addEventListener('click', () => act(() => api(APP_ROOT + '/api/participant/advance', {})));
    $('skip')?.addEventListener('click', () => act(() => api(APP_ROOT + '/api/participant/advance', {skip: true})));
    updateTeaching();
  } else if (s.kind === 'questionnaire') {
    renderQuestionnaire(c, state.questionnaire, s);
  } else {
    c.innerHTML = `<h2>Done</h2><p class="thanks">${para(state.thanks)}</p>
      ${state.completion_code ? `<p>Your completion code: <code id="code">${esc(state.completion_code)}</code></p>` : ''}
      ${state.completion_url ? `<p id="redirect">Taking you back to the recruitment site… <a id="completionlink" rel="noreferrer" href="${esc(state.completion_url)}">continue</a></p>` : ''}`;
    $('progress').textContent = 'Finished';
    $('withdraw').hidden = true;
    if (state.completion_url) { clearInterval(timer); setTimeout(() => { location.href = state.completion_url; }, 1500); }
  }
}

function updateTeaching() {
  const t = state?.teaching;
  if (!t || !$('teachstate')) return;
  const left = Math.ceil(t.left_s / 60);
  $('teachstate').textContent = t.is_complete ? 'Done — you can continue.'
    : t.session_id ? (t.episodes ? `${t.episodes_done} of ${plural(t.episodes, 'episode')} done.` : `${plural(left, 'minute')} left.`) : '';
  $('next').hidden = !t.is_complete;
  $('start').hidden = t.is_complete;
}

async function startTeaching() {
  try {
    const r = await api(APP_ROOT + '/api/participant/start', {});
    location.href = APP_ROOT + r.teach_url;
  } catch (e) { say(e.message); }
}

async function act(fn) {
  try { state = await fn(); shownStep = null; await refresh(true); } catch (e) { say(e.message); }
}

function renderQuestionnaire(c, q, s) {
  const after = q.about ? `<p class="sub">About “${esc(q.about)}”, which you just finished.</p>` : '';
  const items = q.items.map((it, n) => {
    const id = `q_${it.id}`;
    let input;
    if (it.type === 'likert') {
      const opts = [];
      for (let v = 1; v <= it.scale; v++) opts.push(`<label class="pt"><input type="radio" name="${id}" value="${v}"><span>${v}</span></label>`);
      input = `<div class="likert"><span class="lo">${esc(it.low_label)}</span>${opts.join('')}<span class="hi">${esc(it.high_label)}</span></div>`;
    } else if (it.type === 'slider') {
      // No thumb until the person clicks: a pre-set thumb anchors answers, and a click where it
      // sits would change nothing and so record nothing.
      input = `<div class="slider"><span class="lo">${esc(it.low_label)}</span>
        <input type="range" class="unset" id="${id}" min="${it.min}" max="${it.max}" step="${it.step}" value="${it.min}" aria-valuetext="not answered">
        <span class="hi">${esc(it.high_label)}</span> <output id="${id}_out">click the line</output></div>`;
    } else if (it.type === 'choice') {
      input = `<div class="choice">${it.options.map((o) => `<label><input type="radio" name="${id}" value="${esc(o)}"> ${esc(o)}</label>`).join('')}</div>`;
    } else {
      input = `<textarea id="${id}" maxlength="${it.max_length}" rows="3"></textarea>`;
    }
    return `<fieldset class="item" data-item="${esc(it.id)}"><legend>${n + 1}. ${esc(it.text)}</legend>${input}</fieldset>`;
  }).join('');
  c.innerHTML = `<h2>${esc(q.title)}</h2>${after}<form id="qform" novalidate>${items}<button type="submit">Submit</button></form>`;
  for (const r of c.querySelectorAll('input[type=range]')) {
    const set = (ev) => {
      if (ev && ev.type === 'pointerdown' && r.max > r.min) {
        // Where the click landed, so a click on the thumb's old spot counts too.
        const box = r.getBoundingClientRect();
        const f = Math.min(1, Math.max(0, (ev.clientX - box.left) / box.width));
        const step = Number(r.step), lo = Number(r.min), hi = Number(r.max);
        r.value = String(Math.min(hi, lo + Math.round((f * (hi - lo)) / step) * step));
      }
      r.classList.remove('unset');
      r.dataset.touched = '1';
      r.setAttribute('aria-valuetext', r.value);
      $(`${r.id}_out`).textContent = r.value;
      r.closest('fieldset').classList.remove('missing');
    };
    for (const ev of ['pointerdown', 'input', 'change', 'keydown']) r.addEventListener(ev, set);
  }
  for (const el of c.querySelectorAll('input[type=radio], textarea')) {
    el.addEventListener('input', () => el.closest('fieldset').classList.remove('missing'));
  }
  $('qform').addEventListener('submit', (ev) => {
    ev.preventDefault();
    const answers = {};
    for (const it of q.items) {
      const id = `q_${it.id}`;
      if (it.type === 'likert' || it.type === 'choice') {
        const v = c.querySelector(`input[name="${id}"]:checked`);
        if (v) answers[it.id] = it.type === 'likert' ? Number(v.value) : v.value;
      } else if (it.type === 'slider') {
        const el = $(id);
        if (el.dataset.touched) answers[it.id] = Number(el.value);
      } else {
        const v = $(id).value;
        if (v.trim()) answers[it.id] = v;
      }
    }
    const missing = q.items.filter((it) => (it.is_required || q.kind !== 'custom') && !(it.id in answers));
    for (const f of c.querySelectorAll('fieldset.item')) f.classList.toggle('missing', missing.some((it) => it.id === f.dataset.item));
    if (missing.length) {
      say(`Please answer the ${missing.length === 1 ? 'question' : 'questions'} marked in red: ${missing.map((it) => q.items.indexOf(it) + 1).join(', ')}`);
      c.querySelector('fieldset.missing')?.scrollIntoView({block: 'center'});
      return;
    }
    act(() => api(APP_ROOT + '/api/participant/questionnaire', {questionnaire: q.name, answers}));
  });
}

$('withdraw').addEventListener('click', async () => {
  if (!confirm('Withdraw from the study? Everything recorded about you will be deleted. This cannot be undone.')) return;
  try {
    const r = await api(APP_ROOT + '/api/participant/withdraw', {confirm: true});
    $('content').innerHTML = `<p class="thanks" id="withdrawn">${esc(r.message)}</p>`;
    $('progress').textContent = '';
    $('withdraw').hidden = true;
    clearInterval(timer);
  } catch (e) { say(e.message); }
});

const timer = setInterval(() => refresh(false), 3000);
refresh(true);
