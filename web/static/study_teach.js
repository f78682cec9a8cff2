// Added to the teach page for study sessions: a progress banner, a blinded page (no task, agent,
// mode or phase names), no speed/mode/end controls (they would change the condition), no
// Pause/Restart unless the block allows them, the cost curve only if the block shows it, and a
// Continue button once the block's budget is used. Settings come from <body data-*>.
'use strict';
// The app's path prefix behind a reverse proxy (the server defines it in every page).
const APP_ROOT = window.COACHLAB_ROOT || '';
(() => {
  const $ = (id) => document.getElementById(id);
  const body = document.body.dataset;
  const hide = (el) => { if (el) el.hidden = true; };
  hide($('modesel')?.closest('label'));
  hide($('speed')?.closest('label'));
  hide($('end'));
  for (const id of ['mode', 'phase', 'step']) hide($(id)?.closest('div'));
  if (body.pause !== '1') { hide($('pause')); hide($('reset')); }
  if (body.view === '2d') { hide($('toggleview')); hide($('viser')); }
  if (body.curve === '0') {  // no cost anywhere: curve, its heading, the running cost
    hide($('curve'));
    hide($('curve')?.previousElementSibling);
    hide($('cost')?.closest('div'));
  }
  $('title').textContent = '';
  hide(document.querySelector('header strong'));  // the app's name ("coachlab") names an agent
  const bar = document.createElement('div');
  bar.id = 'studybar';
  bar.innerHTML = '<span id="studypart"></span> <span id="studyprog"></span> <span class="spacer"></span>' +
    '<a href="' + APP_ROOT + '/study" id="studyback">study page</a> <button id="studynext" hidden>Continue</button>';
  document.body.prepend(bar);
  let st = null;
  let shownCalib = false;
  window.coachlabStudyTeach = {state: () => st, refresh: () => poll()};
  const plural = (n, w) => `${n} ${w}${n === 1 ? '' : 's'}`;
  const clock = (s) => `${Math.floor(s / 60)}:${String(Math.floor(s % 60)).padStart(2, '0')}`;
  async function poll() {
    try {
      const r = await fetch(APP_ROOT + '/api/participant');
      if (!r.ok) { $('studyprog').textContent = (await r.json()).detail || ''; return; }
      st = await r.json();
      const t = st.teaching;
      if (!t) { location.href = APP_ROOT + '/study'; return; }
      $('studypart').textContent = t.label;
      $('title').textContent = t.label;
      document.title = t.label;
      const parts = [];
      if (t.episodes) parts.push(`${t.episodes_done} of ${plural(t.episodes, 'episode')}`);
      if (t.min_s > 0) parts.push(`${clock(t.left_s)} left`);
      $('studyprog').textContent = t.is_complete ? '· done' : `· ${parts.join(' · ')}`;
      const calib = t.calibration;
      const needsCalib = calib && calib.is_required && calib.status === 'needed';
      $('studynext').hidden = !t.is_complete || needsCalib;
      if (calib && calib.status === 'needed' && !shownCalib && window.coachlabCalibration) {
        shownCalib = true;  // once per page: the reaction test comes before the practice
        window.coachlabCalibration.show();
      }
      window.coachlab?.refreshOverlay?.();
    } catch (e) { /* offline: keep the last state */ }
  }
  $('studynext').addEventListener('click', async () => {
    $('studynext').disabled = true;
    const r = await fetch(APP_ROOT + '/api/participant/advance', {method: 'POST', headers: {'content-type': 'application/json'}, body: '{}'});
    if (r.ok) { location.href = APP_ROOT + '/study'; return; }
    $('studyprog').textContent = (await r.json()).detail || 'could not continue';
    $('studynext').disabled = false;
  });
  poll();
  setInterval(poll, 1000);
})();
