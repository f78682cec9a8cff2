#!/bin/sh
# The app container's start command (Dockerfile CMD). tests/e2e/test_compose.py runs this very
# file against a real PostgreSQL without Docker. Settings come from COACHLAB_* variables.
set -eu
# The database may still be starting (compose also waits for its healthcheck).
coachlab db wait --timeout "${COACHLAB_DB_WAIT_SECONDS:-60}"
# Migrate on start unless told not to; the app itself refuses an out-of-date schema.
if [ "${COACHLAB_MIGRATE_ON_START:-1}" = "1" ]; then
    coachlab db upgrade
fi
# Arguments go on to coachlab serve (the compose test passes --fd, a socket it bound).
exec coachlab serve --log-level "${COACHLAB_LOG_LEVEL:-info}" "$@"
