# The scaled-out deployment: API + Celery workers + beat on Redis and PostgreSQL.
# docker compose up --build; then: docker compose exec api leafgrow farms create "My farm"
x-leafgrow-env: &leafgrow-env
  LEAFGROW_DATABASE_URL: postgresql+psycopg://leafgrow:leafgrow@postgres:5432/leafgrow
  LEAFGROW_BROKER_URL: redis://redis:6379/0
  LEAFGROW_STORAGE_DIR: /data/scans
  LEAFGROW_LOG_JSON: "1"

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: leafgrow
      POSTGRES_PASSWORD: leafgrow
      POSTGRES_DB: leafgrow
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U leafgrow -d leafgrow"]
      interval: 5s
      timeout: 5s
      retries: 20

  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redisdata:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20

  migrate:
    build: .
    command: ["leafgrow", "migrate"]
    environment: *leafgrow-env
    depends_on:
      postgres:
        condition: service_healthy

  api:
    build: .
    command: ["leafgrow", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-migrate"]
    environment: *leafgrow-env
    ports:
      - "8000:8000"
    volumes:
      - scans:/data/scans
    depends_on:
      migrate:
        condition: service_completed_successfully
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request;urllib.request.urlopen('http://127.0.0.1:8000/readyz')"]
      interval: 10s
      timeout: 5s
      retries: 10

  worker:
    build: .
    command: ["leafgrow", "worker", "--queues", "scans,webhooks", "--concurrency", "2"]
    environment: *leafgrow-env
    volumes:
      - scans:/data/scans
    stop_grace_period: 10m
    depends_on:
      migrate:
        condition: service_completed_successfully
      redis:
        condition: service_healthy

  beat:
    build: .
    command: ["leafgrow", "beat", "--schedule", "/data/celerybeat-schedule"]
    environment: *leafgrow-env
    volumes:
      - scans:/data/scans
    depends_on:
      redis:
        condition: service_healthy

volumes:
  pgdata:
  redisdata:
  scans:
