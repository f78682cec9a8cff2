// coachlab study page: participants and invite links, live dashboard (polled), aggregate curves,
// export, open/close, deletion.
'use strict';
// The app's path prefix behind a reverse proxy (the server defines it in every page).
const APP_ROOT = window.COACHLAB_ROOT || '';

const $ = (id) => document.getElementById(id);
const studyId = decodeURIComponent(location.pathname.split('/').filter(Boolean).pop());
let study = null;
let pollTimer = null;
let nPolls = 0;
window.coachlabStudy = {polls: () => nPolls};

function esc(s) { return String(s ?? '').replace(/[&<>"']/g, (c) => ({'&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;'}[c])); }

async function api(path, opts = {}) {
  const r = await fetch(path, opts);
  if (r.status === 401) { location.href = APP_ROOT + '/admin/login?next=' + encodeURIComponent(location.pathname); throw new Error('login'); }
  const body = r.headers.get('content-type')?.includes('json') ? await r.json() : null;
  if (!r.ok) throw new Error(body?.detail || r.statusText);
  return body;
}

function say(text) { $('message').textContent = text; }

async function loadStudy() {
  study = await api(APP_ROOT + `/api/studies/${encodeURIComponent(studyId)}`);
  document.title = `coachlab — ${study.name}`;
  $('title').textContent = study.name;
  $('status').textContent = study.status;
  $('toggle').textContent = study.status === 'open' ? 'Close study' : 'Reopen study';
  const d = study.definition;
  $('summary').textContent = `${d.conditions.length} conditions (${study.conditions.join(', ')}), ` +
    `${study.counterbalance} order, tasks ${study.tasks.join(', ')}, seed ${study.seed}.`;
  $('definition').textContent = study.source || JSON.stringify(d, null, 2);
  // What in the valid definition will probably not work as meant (e.g. the pendulum's credit).
  const advisories = study.advisories || [];
  $('advisories').querySelector('ul').replaceChildren(...advisories.map((text) => { const li = document.createElement('li'); li.textContent = text; return li; }));
  $('advisories').hidden = advisories.length === 0;
  if (study.open_link) {
    const r = d.recruitment;
    const q = [r.participant_param, r.study_param, r.session_param].map((n) => `${n}={{%${n}%}}`).join('&');
    $('openlinkurl').textContent = `${location.origin}${study.open_link}?${q}`;
    $('openlink').hidden = false;
  }
  $('export').href = APP_ROOT + `/api/studies/${encodeURIComponent(studyId)}/export`;
  $('curvesjson').href = APP_ROOT + `/api/studies/${encodeURIComponent(studyId)}/curves`;
}

function sparkline(canvas, costs) {
  const g = canvas.getContext('2d');
  const w = canvas.width, h = canvas.height;
  g.clearRect(0, 0, w, h);
  if (!costs.length) { g.fillStyle = '#999'; g.font = '10px system-ui'; g.fillText('no episodes', 4, h / 2 + 3); return; }
  const lo = Math.min(...costs), hi = Math.max(...costs), span = hi - lo || 1;
  const x = (i) => 4 + (costs.length === 1 ? 0 : (i / (costs.length - 1)) * (w - 8));
  const y = (v) => 4 + (1 - (v - lo) / span) * (h - 8);
  g.strokeStyle = '#2a6ad0'; g.lineWidth = 1.5; g.beginPath();
  costs.forEach((v, i) => (i ? g.lineTo(x(i), y(v)) : g.moveTo(x(i), y(v))));
  g.stroke();
  g.fillStyle = '#2a6ad0';
  costs.forEach((v, i) => g.fillRect(x(i) - 1.5, y(v) - 1.5, 3, 3));
}

function nowText(p) {
  const s = p.step;
  if (s.kind === 'condition') return `condition ${esc(s.condition)} (${s.position + 1}/${p.order.length})`;
  if (s.kind === 'questionnaire') return `questionnaire ${esc(s.questionnaire)}${s.condition ? ' after ' + esc(s.condition) : ''}`;
  return esc(s.kind);
}

async function poll() {
  try {
    const d = await api(APP_ROOT + `/api/studies/${encodeURIComponent(studyId)}/dashboard`);
    nPolls++;
    $('online').textContent = `${d.n_online} online`;
    const tbody = $('dash').querySelector('tbody');
    const keep = new Set();
    for (const p of d.participants) {
      keep.add(p.id);
      let tr = tbody.querySelector(`tr[data-id="${p.id}"]`);
      if (!tr) {
        tr = document.createElement('tr');
        tr.dataset.id = p.id;
        tr.innerHTML = `<td class="label"></td><td class="online"></td><td class="pstatus"></td><td class="order"></td>
          <td class="now"></td><td class="instep"></td><td class="seen"></td><td class="episode"></td><td><canvas width="220" height="44"></canvas></td>
          <td><button class="relink" title="replace the invite link (the old one stops working)">New link</button>
          <button class="del danger">Delete data</button></td>`;
        tr.querySelector('.relink').addEventListener('click', () => relink(p.id, p.label));
        tr.querySelector('.del').addEventListener('click', () => removeParticipant(p.id, p.label));
        tbody.append(tr);
      }
      tr.querySelector('.label').textContent = p.label + (p.external_id ? ` (${p.external_id})` : '');
      tr.querySelector('.online').innerHTML = p.is_online ? '<span class="dot on"></span> online' : '<span class="dot"></span>';
      const cal = p.calibration;  // the reaction test: median delay, or why there is none
      const delay = !cal ? '' : cal.status === 'done' ? ` · delay ${(cal.median_s * 1000).toFixed(0)} ms` : ' · reaction test failed';
      tr.querySelector('.pstatus').textContent = p.status + delay;
      tr.querySelector('.order').textContent = p.order.join(' → ');
      tr.querySelector('.now').innerHTML = nowText(p);
      const live = p.live;
      const mmss = (s) => `${Math.floor(s / 60)}:${String(Math.floor(s % 60)).padStart(2, '0')}`;
      const budget = live && live.running_s !== null ? ` · ${mmss(live.running_s)}${live.budget_s ? ' of ' + mmss(live.budget_s) : live.min_s ? ' (min ' + mmss(live.min_s) + ')' : ''} run` : '';
      tr.querySelector('.episode').textContent = live ? `${live.episode + 1}${live.pace && live.pace !== 'running' ? ` (${live.pace})` : ''}, step ${live.step}, ${live.n_presses ?? 0} presses${budget}` : '–';
      tr.querySelector('.instep').textContent = p.time_in_step_s !== null ? mmss(p.time_in_step_s) : '–';
      tr.querySelector('.seen').textContent = p.last_seen ? `${mmss(Math.max(0, d.server_time - p.last_seen))} ago` : 'never';
      const current = live ? live.condition : p.step.condition;
      sparkline(tr.querySelector('canvas'), (current && p.curves[current]) || []);
    }
    for (const tr of [...tbody.children]) if (!keep.has(tr.dataset.id)) tr.remove();
    if (nPolls % 10 === 1) $('plot').src = APP_ROOT + `/api/studies/${encodeURIComponent(studyId)}/curves.png?t=${Date.now()}`;
  } catch (e) { say(e.message); }
}

async function relink(id, label) {
  if (!confirm(`Replace ${label}'s invite link? The old link stops working.`)) return;
  const r = await api(APP_ROOT + `/api/studies/${encodeURIComponent(studyId)}/participants/${id}/link`, {method: 'POST'});
  showLinks([{label, link: r.link}]);
}

async function removeParticipant(id, label) {
  if (!confirm(`Delete every row of ${label} (sessions, key presses, answers)? This cannot be undone.`)) return;
  try {
    const r = await api(APP_ROOT + `/api/studies/${encodeURIComponent(studyId)}/participants/${id}`, {method: 'DELETE'});
    const n = Object.values(r.rows_removed).reduce((a, b) => a + b, 0);
    say(`Deleted ${label}: ${n} rows removed.`);
    poll();
  } catch (e) { say(e.message); }
}

function showLinks(items) {
  $('links').hidden = false;
  const ul = $('linklist');
  for (const p of items) {
    const li = document.createElement('li');
    li.innerHTML = `<b>${esc(p.label)}</b> <input readonly size="70" value="${esc(p.link)}"> <button>Copy</button>`;
    li.querySelector('button').addEventListener('click', () => navigator.clipboard?.writeText(p.link));
    ul.append(li);
  }
}

$('add').addEventListener('click', async () => {
  try {
    const r = await api(APP_ROOT + `/api/studies/${encodeURIComponent(studyId)}/participants`, {method: 'POST',
      headers: {'content-type': 'application/json'}, body: JSON.stringify({n: Number($('n').value)})});
    showLinks(r.participants);
    poll();
  } catch (e) { say(e.message); }
});
$('copyall').addEventListener('click', () => {
  const text = [...$('linklist').querySelectorAll('li')].map((li) => `${li.querySelector('b').textContent}\t${li.querySelector('input').value}`).join('\n');
  navigator.clipboard?.writeText(text);
});
$('toggle').addEventListener('click', async () => {
  try {
    await api(APP_ROOT + `/api/studies/${encodeURIComponent(studyId)}`, {method: 'PATCH', headers: {'content-type': 'application/json'},
      body: JSON.stringify({status: study.status === 'open' ? 'closed' : 'open'})});
    loadStudy();
  } catch (e) { say(e.message); }
});
$('delete').addEventListener('click', async () => {
  if (!confirm(`Delete the study ${study.name} and all its data?`)) return;
  try {
    await api(APP_ROOT + `/api/studies/${encodeURIComponent(studyId)}`, {method: 'DELETE'});
    location.href = APP_ROOT + '/admin';
  } catch (e) { say(e.message); }
});
$('logout').addEventListener('click', async () => { await fetch(APP_ROOT + '/api/auth/logout', {method: 'POST'}); location.href = APP_ROOT + '/admin/login'; });

loadStudy().then(() => { poll(); pollTimer = setInterval(poll, 1000); }).catch((e) => say(e.message));
