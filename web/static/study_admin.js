// coachlab study admin: list studies, create one from a YAML/JSON definition.
'use strict';
// The app's path prefix behind a reverse proxy (the server defines it in every page).
const APP_ROOT = window.COACHLAB_ROOT || '';

const $ = (id) => document.getElementById(id);
const EXAMPLE = `name: cartpole-hybrids
description: COACH vs. the COACH+PS hybrids on the cart-pole (paper Sec. 5).
consent: |
  You will teach a simulated cart-pole with the arrow keys for about 15 minutes.
  We record your key presses and the robot's behaviour, nothing else.
  You may withdraw at any time from your link; your data will then be deleted.
counterbalance: balanced
practice: {task: cartpole, agent: coach, mode: teleop, episodes: 2}
conditions:
  - {name: coach, task: cartpole, agent: coach, episodes: 10}
  - {name: sequential, task: cartpole, agent: sequential, episodes: 10, params: {n_coach_episodes: 5}}
  - {name: simultaneous, task: cartpole, agent: simultaneous, episodes: 10}
questionnaires:
  - {name: tlx, kind: nasa_tlx}
  - {name: sus, kind: sus, when: end}
  - name: final
    kind: custom
    when: end
    items:
      - {id: preferred, text: "The robot learned what I wanted.", type: likert, scale: 7, low_label: disagree, high_label: agree}
      - {id: comments, text: "Anything else?", type: text, max_length: 2000, is_required: false}
`;

function esc(s) { return String(s ?? '').replace(/[&<>"']/g, (c) => ({'&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;'}[c])); }

async function api(path, opts = {}) {
  const r = await fetch(path, opts);
  if (r.status === 401) { location.href = APP_ROOT + '/admin/login?next=' + encodeURIComponent(location.pathname); throw new Error('login'); }
  const body = r.headers.get('content-type')?.includes('json') ? await r.json() : null;
  if (!r.ok) { const e = new Error(body?.detail || r.statusText); e.body = body; throw e; }
  return body;
}

async function load() {
  const {studies} = await api(APP_ROOT + '/api/studies');
  const tbody = $('studies').querySelector('tbody');
  tbody.replaceChildren();
  $('empty').hidden = studies.length > 0;
  for (const s of studies) {
    const n = Object.values(s.participants || {}).reduce((a, b) => a + b, 0);
    const tr = document.createElement('tr');
    tr.innerHTML = `<td><a href="${APP_ROOT}/admin/studies/${esc(s.id)}">${esc(s.name)}</a></td><td>${esc(s.status)}</td>
      <td>${esc(s.conditions.join(', '))}</td><td>${esc(s.counterbalance)}</td><td>${n}</td>
      <td>${new Date(s.created_at * 1000).toLocaleString()}</td>`;
    tbody.append(tr);
  }
}

// What in a valid definition will probably not work as meant (the server's advisories).
function showAdvisories(list) {
  $('valid').hidden = true;
  const box = $('advisories');
  box.querySelector('ul').replaceChildren(...list.map((text) => { const li = document.createElement('li'); li.textContent = text; return li; }));
  box.hidden = list.length === 0;
}

function showErrors(e) {
  const errs = e.body?.errors;
  $('errors').textContent = errs ? errs.map((x) => `${x.path || '(document)'}${x.line ? ` (line ${x.line})` : ''}: ${x.message}`).join('\n') : e.message;
}

function definitionRequest() {
  const text = $('definition').value;
  const isJson = text.trim().startsWith('{');
  return {method: 'POST', headers: {'content-type': isJson ? 'application/json' : 'application/yaml'}, body: text};
}

$('definition').value = EXAMPLE;
$('file').addEventListener('change', async (e) => { const f = e.target.files[0]; if (f) $('definition').value = await f.text(); });
$('check').addEventListener('click', async () => {
  $('errors').textContent = '';
  showAdvisories([]);
  try {
    const r = await api(APP_ROOT + '/api/studies/validate', definitionRequest());
    showAdvisories(r.advisories);
    $('valid').hidden = r.advisories.length > 0;
  } catch (e) {
    showErrors(e);
  }
});
$('create').addEventListener('click', async () => {
  $('errors').textContent = '';
  showAdvisories([]);
  try {
    const s = await api(APP_ROOT + '/api/studies', definitionRequest());
    location.href = APP_ROOT + '/admin/studies/' + s.id;  // its page shows the advisories
  } catch (e) {
    showErrors(e);
  }
});
$('logout').addEventListener('click', async () => { await fetch(APP_ROOT + '/api/auth/logout', {method: 'POST'}); location.href = APP_ROOT + '/admin/login'; });
load();
