# coachlab server image: `docker compose up` (see docker-compose.yml).
FROM python:3.11-slim
WORKDIR /app
COPY . /app
RUN pip install --no-cache-dir '.[fast,postgres]'
ENV COACHLAB_HOST=0.0.0.0 COACHLAB_PORT=8000 COACHLAB_VISER_HOST=0.0.0.0
EXPOSE 8000 8080-8087
CMD ["coachlab", "serve"]
