"""The server's kernel warming compiles in a child process only what must be compiled.

Compiling a kernel holds the process's GIL for seconds, so a server compiles in a child process
(into numba's disk cache) and then loads the result; a kernel already in numba's disk cache or
already loaded in the server's process needs no child (it cost about 4 s of CPU per start).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import pytest

pytest.importorskip("numba")

# Run in a fresh process on the given numba cache folder: start a server whose warming covers
# the pendulum only, twice; report what each warming had a child compile, whether this
# process compiled anything itself, and whether the pendulum's kernel ended up loaded.
_SERVE_TWICE = """
import json, sys, tempfile, time
from numba.core import event
import coachlab.server.app as app_module
from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.sims.registry import make
from coachlab.teaching.compiled import is_warm


class Compiled(event.Listener):
    # Counts the compilations that ended with a new overload (a refused one adds none).
    n = 0

    def on_start(self, evt):
        pass

    def on_end(self, evt):
        if tuple(evt.data["args"]) in evt.data["dispatcher"].overloads:
            Compiled.n += 1


app_module.task_names = lambda: ("pendulum",)
out = {}
with event.install_listener("numba:compile", Compiled()):
    for run in ("first", "second"):
        with tempfile.TemporaryDirectory() as tmp:
            with ServerThread(Settings(port=0, data_dir=tmp, viser=False)) as srv:
                while not srv.app.state.warming.done():
                    time.sleep(0.05)
                out[run] = srv.app.state.warming.result()
out["compiled_here"] = Compiled.n
out["loaded"] = is_warm(make("pendulum"))
print(json.dumps(out))
"""


def _serve_twice(cache_dir: str) -> dict[str, object]:
    env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir}
    run = subprocess.run(
        [sys.executable, "-c", _SERVE_TWICE],
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout.strip().splitlines()[-1])


@pytest.mark.timeout(900)
def test_a_child_compiles_only_on_a_cold_cache_and_never_when_loaded(tmp_path):
    cold = _serve_twice(str(tmp_path / "numba"))  # an empty cache folder: nothing is cached
    # Cold: the child compiled the pendulum's kernel, this process only loaded it (no
    # compilation here: that is what the child is for), and the second server, in the same
    # process, found it loaded and started no child.
    assert cold == {"first": ["pendulum"], "second": [], "compiled_here": 0, "loaded": True}
    # A new process on the now warm disk cache loads it without a child.
    warm = _serve_twice(str(tmp_path / "numba"))
    assert warm == {"first": [], "second": [], "compiled_here": 0, "loaded": True}


def test_refusing_to_compile_refuses_this_thread_only():
    import numba

    from coachlab.teaching.compiled import KernelNotCached, refusing_to_compile

    def double(x):
        return 2 * x

    mine, other = numba.njit(double), numba.njit(double)
    got: list[object] = []
    with refusing_to_compile():
        with pytest.raises(KernelNotCached):
            mine(1.0)
        thread = threading.Thread(target=lambda: got.append(other(1.0)))
        thread.start()
        thread.join(120)
    assert got == [2.0], "another thread compiles as usual"
    assert mine(1.0) == 2.0, "outside, this thread compiles again"
    with refusing_to_compile():
        assert mine(3.0) == 6.0, "what is compiled already is used"
