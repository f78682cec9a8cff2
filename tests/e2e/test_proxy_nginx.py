"""Behind nginx (deploy/nginx.conf, a self-signed certificate) on loopback: the same checks as
behind Caddy (test_proxy_caddy.check_teach_page_through_proxy). Skips if nginx is absent.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import time
from pathlib import Path

import httpx
import pytest
from test_proxy_caddy import ADMIN_TOKEN, ROOT, check_teach_page_through_proxy

from coachlab.server.runner import ServerThread, free_port
from coachlab.server.settings import Settings

pytestmark = pytest.mark.browser

CONF = Path(__file__).resolve().parents[2] / "deploy" / "nginx.conf"
NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)


@pytest.fixture
def nginx(tmp_path):
    if NGINX is None:
        pytest.skip("nginx is not installed (apt-get install nginx; .ci/run does)")
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj",
         "/CN=127.0.0.1", "-keyout", str(key), "-out", str(cert)],
        check=True, capture_output=True,
    )  # fmt: skip
    settings = Settings(
        port=0, data_dir=tmp_path, viser=True, root_path=ROOT, admin_token=ADMIN_TOKEN
    )
    srv = ServerThread(settings).start()
    port = free_port()
    site = CONF.read_text()
    for name, value in {"SERVER_NAME": "127.0.0.1", "HTTPS_LISTEN": f"127.0.0.1:{port}",
                        "CERT": str(cert), "KEY": str(key), "ROOT_PATH": ROOT,
                        "UPSTREAM": f"127.0.0.1:{srv.settings.port}"}.items():  # fmt: skip
        site = site.replace(f"@{name}@", value)
    code = [line for line in site.splitlines() if not line.lstrip().startswith("#")]
    assert not [line for line in code if re.search(r"@[A-Z_]+@", line)], "a placeholder is left"
    (tmp_path / "site.conf").write_text(site)
    (tmp_path / "nginx.conf").write_text(
        f"daemon off;\nworker_processes 1;\npid {tmp_path}/nginx.pid;\n"
        f"error_log {tmp_path}/error.log warn;\nevents {{}}\n"
        f"http {{\n access_log off;\n client_body_temp_path {tmp_path}/body;\n"
        f" proxy_temp_path {tmp_path}/proxy;\n include {tmp_path}/site.conf;\n}}\n"
    )
    proc = subprocess.Popen([NGINX, "-p", str(tmp_path), "-c", str(tmp_path / "nginx.conf")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)  # fmt: skip
    base = f"https://127.0.0.1:{port}{ROOT}"
    try:
        deadline = time.monotonic() + 20
        while True:
            try:
                if httpx.get(base + "/api/health", verify=False, timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            log = tmp_path / "error.log"
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(
                    "nginx did not come up: " + (log.read_text() if log.exists() else "")
                )
            time.sleep(0.2)
        yield srv, base
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        srv.stop()


def test_teach_page_through_nginx_https(browser, nginx):
    check_teach_page_through_proxy(browser, *nginx)
