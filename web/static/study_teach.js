// Added to the teach page for study sessions: a progress banner, no speed/mode/end controls (they
// would change the condition), and a Continue button once the condition's budget is used.
'use strict';
(() => {
  const hide = (el) => { if (el) el.hidden = true; };
  hide(document.getElementById('modesel')?.closest('label'));
  hide(document.getElementById('speed')?.closest('label'));
  hide(document.getElementById('end'));
  const bar = document.createElement('div');
  bar.id = 'studybar';
  bar.innerHTML = '<span id="studypart"></span> <span id="studyprog"></span> <span class="spacer"></span>' +
    '<a href="/study" id="studyback">study page</a> <button id="studynext" hidden>Continue</button>';
  document.body.prepend(bar);
  const $ = (id) => document.getElementById(id);
  let st = null;
  window.coachlabStudyTeach = {state: () => st};
  async function poll() {
    try {
      const r = await fetch('/api/participant');
      if (!r.ok) { $('studyprog').textContent = (await r.json()).detail || ''; return; }
      st = await r.json();
      const s = st.step;
      const t = st.teaching;
      if (!t) { location.href = '/study'; return; }
      $('studypart').textContent = s.kind === 'practice' ? 'Practice' : `Part ${s.position + 1} of ${st.n_conditions}`;
      $('studyprog').textContent = t.episodes ? `· ${t.episodes_done} of ${t.episodes} episodes`
        : `· ${Math.max(0, Math.ceil((t.minutes * 60 - t.elapsed) / 60))} min left`;
      $('studynext').hidden = !t.is_complete;
    } catch (e) { /* offline: keep the last state */ }
  }
  $('studynext').addEventListener('click', async () => {
    $('studynext').disabled = true;
    const r = await fetch('/api/participant/advance', {method: 'POST', headers: {'content-type': 'application/json'}, body: '{}'});
    if (r.ok) { location.href = '/study'; return; }
    $('studyprog').textContent = (await r.json()).detail || 'could not continue';
    $('studynext').disabled = false;
  });
  poll();
  setInterval(poll, 1000);
})();
