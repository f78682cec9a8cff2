# coachlab study server: the app, PostgreSQL and Caddy (the only service with published ports).
#   cp .env.example .env   # then set the secrets and the site address (see docs/deploy.md)
#   docker compose up -d --build
# CI validates this file (`docker-compose config`, tests/e2e/test_compose.py) and runs the app
# container's start command (deploy/start.sh) against a real PostgreSQL without Docker; the
# project's machines reach no image registry, so the images themselves are not built there.
services:
  db:
    image: postgres:16
    restart: unless-stopped
    environment:
      POSTGRES_USER: coachlab
      POSTGRES_DB: coachlab
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U coachlab -d coachlab"]
      interval: 5s
      timeout: 5s
      retries: 30

  app:
    build: .
    restart: unless-stopped
    depends_on:
      db:
        condition: service_healthy
    env_file: .env
    environment:
      COACHLAB_DATABASE_URL: postgresql+psycopg://coachlab:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}@db:5432/coachlab
      COACHLAB_ADMIN_TOKEN: ${COACHLAB_ADMIN_TOKEN:?set COACHLAB_ADMIN_TOKEN in .env}
      COACHLAB_HOST: 0.0.0.0
      COACHLAB_PORT: "8000"
      COACHLAB_ROOT_PATH: ${COACHLAB_ROOT_PATH:-/coachlab}
      # Only Caddy reaches the app (no published port), from an address compose picks.
      COACHLAB_FORWARDED_ALLOW_IPS: "*"
    volumes:
      - appdata:/data
    expose:
      - "8000"

  caddy:
    image: caddy:2
    restart: unless-stopped
    depends_on:
      app:
        condition: service_healthy
    ports:
      - "80:80"
      - "443:443"
      - "443:443/udp"
    environment:
      COACHLAB_SITE: ${COACHLAB_SITE:?set COACHLAB_SITE in .env (the public domain)}
      COACHLAB_TLS: ${COACHLAB_TLS:-}
      COACHLAB_ROOT_PATH: ${COACHLAB_ROOT_PATH:-/coachlab}
      COACHLAB_UPSTREAM: app:8000
    volumes:
      - ./deploy/Caddyfile:/etc/caddy/Caddyfile:ro
      - caddy_data:/data
      - caddy_config:/config

volumes:
  pgdata:
  appdata:
  caddy_data:
  caddy_config:
