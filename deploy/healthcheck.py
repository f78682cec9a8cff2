"""The app container's healthcheck (Dockerfile HEALTHCHECK): GET /api/health on loopback.

Exit 0 when the app answers 200 with its database writer alive, else 1. Standard library only.
"""

import json
import os
import sys
import urllib.request

port = os.environ.get("COACHLAB_PORT", "8000")
root = os.environ.get("COACHLAB_ROOT_PATH", "").rstrip("/")
url = f"http://127.0.0.1:{port}{root}/api/health"
try:
    with urllib.request.urlopen(url, timeout=3) as response:
        body = json.load(response)
        sys.exit(0 if response.status == 200 and body.get("db_writer_alive") else 1)
except (OSError, ValueError) as exc:
    print(f"unhealthy: {url}: {exc}", file=sys.stderr)
    sys.exit(1)
