"""Behind nginx (deploy/nginx.conf, a self-signed certificate) on loopback: the same checks as
behind Caddy (test_proxy_caddy.check_teach_page_through_proxy). Skips if nginx is absent.
"""

from __future__ import annotations

import functools
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from test_proxy_caddy import (
    ROOT,
    answers,
    check_teach_page_through_proxy,
    proxied_settings,
    proxy_running,
)

from coachlab.server.ports import free_port, start_process
from coachlab.server.runner import ServerThread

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
    srv = ServerThread(proxied_settings(tmp_path)).start()

    def start() -> tuple[subprocess.Popen[bytes], str]:
        port = free_port()
        site = CONF.read_text()
        for name, value in {"SERVER_NAME": "127.0.0.1", "HTTPS_LISTEN": f"127.0.0.1:{port}",
                            "CERT": str(cert), "KEY": str(key), "ROOT_PATH": ROOT,
                            "UPSTREAM": f"127.0.0.1:{srv.settings.port}"}.items():  # fmt: skip
            site = site.replace(f"@{name}@", value)
        code = [line for line in site.splitlines() if not line.lstrip().startswith("#")]
        leftover = [line for line in code if re.search(r"@[A-Z_]+@", line)]
        assert not leftover, "a placeholder is left"
        (tmp_path / "site.conf").write_text(site)
        (tmp_path / "nginx.conf").write_text(
            f"daemon off;\nworker_processes 1;\npid {tmp_path}/nginx.pid;\n"
            "error_log stderr warn;\nevents {}\n"
            f"http {{\n access_log off;\n client_body_temp_path {tmp_path}/body;\n"
            f" proxy_temp_path {tmp_path}/proxy;\n include {tmp_path}/site.conf;\n}}\n"
        )
        base = f"https://127.0.0.1:{port}{ROOT}"
        command = [NGINX, "-p", str(tmp_path), "-c", str(tmp_path / "nginx.conf")]
        log = tmp_path / "nginx.log"
        ready = functools.partial(answers, base)
        return start_process(command, log=log, is_ready=ready, timeout_s=20), base

    with proxy_running(start, srv) as base:
        yield srv, base


def test_teach_page_through_nginx_https(browser, nginx):
    check_teach_page_through_proxy(browser, *nginx)
