# coachlab server image (docker-compose.yml builds it): slim base, non-root, healthcheck.
# No image registry is reachable from the project's machines, so CI does not build this image:
# it validates docker-compose.yml and runs deploy/start.sh (this CMD) against a real PostgreSQL.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1

RUN groupadd --system --gid 10001 coachlab \
    && useradd --system --uid 10001 --gid coachlab --home-dir /app --shell /usr/sbin/nologin coachlab \
    && mkdir -p /app /data \
    && chown coachlab:coachlab /data

WORKDIR /app
COPY pyproject.toml README.md ./
COPY coachlab ./coachlab
COPY sims ./sims
COPY learners ./learners
COPY teaching ./teaching
COPY storage ./storage
COPY server ./server
COPY web ./web
COPY bench ./bench
RUN pip install '.[fast,postgres]'
COPY deploy/start.sh /usr/local/bin/coachlab-start
COPY deploy/healthcheck.py /usr/local/bin/coachlab-healthcheck

USER coachlab
ENV COACHLAB_HOST=0.0.0.0 COACHLAB_PORT=8000 COACHLAB_DATA_DIR=/data
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "/usr/local/bin/coachlab-healthcheck"]
CMD ["/usr/local/bin/coachlab-start"]
