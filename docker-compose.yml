# coachlab with PostgreSQL: `docker compose up`, then open http://localhost:8000.
# Not exercised on the project's machines (they run no Docker engine); the same PostgreSQL path
# is tested for real by tests/storage/test_postgres.py against a throwaway cluster.
services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: coachlab
      POSTGRES_PASSWORD: coachlab
      POSTGRES_DB: coachlab
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U coachlab"]
      interval: 2s
      retries: 30
  app:
    build: .
    depends_on:
      db:
        condition: service_healthy
    environment:
      COACHLAB_DATABASE_URL: postgresql+psycopg://coachlab:coachlab@db:5432/coachlab
      COACHLAB_ADMIN_TOKEN: ${COACHLAB_ADMIN_TOKEN:-change-me}
    ports:
      - "8000:8000"
      - "8080-8087:8080-8087"
volumes:
  pgdata:
