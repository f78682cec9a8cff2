"""A gym task's teach page in Debian's Chromium: the env's rendered frames are the 2-D view."""

from __future__ import annotations

import httpx
import pytest

from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings


@pytest.mark.browser
def test_the_page_draws_the_rendered_frames_in_the_2d_view(browser, tmp_path):
    """Debian chromium: the teach page of a gym task paints the env's frames on its canvas."""
    with ServerThread(Settings(port=0, data_dir=tmp_path, viser=False)) as server:
        r = httpx.post(server.url + "/api/sessions", json={"task": "gym:Pendulum-v1", "seed": 6})
        assert r.status_code == 201, r.text
        page = browser.new_page(viewport={"width": 1000, "height": 700})
        try:
            page.goto(f"{server.url}/teach/{r.json()['session_id']}")
            page.wait_for_function("window.coachlab.frames() > 10", timeout=15_000)
            assert page.is_visible("#canvas2d") and not page.is_visible("#viser")
            # Pendulum-v1 draws a red-brown rod (204, 77, 77) on white: count such canvas pixels.
            n_red = page.evaluate(
                """() => {
                  const c = document.getElementById('canvas2d');
                  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
                  let n = 0;
                  for (let i = 0; i < d.length; i += 4)
                    if (d[i] > 150 && d[i + 1] < 120 && d[i + 2] < 120) n++;
                  return n;
                }"""
            )
            assert n_red > 100, f"only {n_red} rod-coloured pixels on the canvas"
        finally:
            page.close()
