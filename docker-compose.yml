# The scaled-out deployment: API + Celery workers + beat on Redis, PostgreSQL and an S3 bucket (MinIO here).
# The API, the workers and beat share nothing else (no volume), so each can run on its own machine: point
# AWS_ENDPOINT_URL at the same bucket service and scale with `docker compose up --scale worker=N`.
# docker compose up --build; then: docker compose exec api leafgrow farms create "My farm"
x-leafgrow-env: &leafgrow-env
  LEAFGROW_DATABASE_URL: postgresql+psycopg://leafgrow:leafgrow@postgres:5432/leafgrow
  LEAFGROW_BROKER_URL: redis://redis:6379/0
  LEAFGROW_STORAGE_URL: s3://leafgrow/scans
  # boto3's standard variables. These are MinIO's root credentials, for a local stack only: in production
  # give leafgrow a user whose policy allows the bucket alone (or an instance role, with no keys here).
  AWS_ENDPOINT_URL: http://minio:9000
  AWS_DEFAULT_REGION: us-east-1
  AWS_ACCESS_KEY_ID: leafgrow
  AWS_SECRET_ACCESS_KEY: leafgrow-minio-secret
  LEAFGROW_LOG_JSON: "1"

x-minio-credentials: &minio-credentials
  MINIO_ROOT_USER: leafgrow
  MINIO_ROOT_PASSWORD: leafgrow-minio-secret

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

  # MinIO's own images left Docker Hub in September 2026; quay.io keeps the last community release.
  # LEAFGROW_MINIO_IMAGE picks another build (a mirror, or a MinIO-compatible server).
  minio:
    image: ${LEAFGROW_MINIO_IMAGE:-quay.io/minio/minio:RELEASE.2025-09-07T16-13-09Z}
    command: ["server", "/data", "--address", ":9000", "--console-address", ":9001"]
    environment: *minio-credentials
    volumes:
      - miniodata:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]  # MinIO's own probe: the image has no curl
      interval: 5s
      timeout: 5s
      retries: 20

  bucket:  # one-shot: creates the bucket (a no-op when it exists)
    image: ${LEAFGROW_MINIO_IMAGE:-quay.io/minio/minio:RELEASE.2025-09-07T16-13-09Z}
    entrypoint: ["/bin/sh", "-c"]
    command:
      - mc alias set local http://minio:9000 "$$MINIO_ROOT_USER" "$$MINIO_ROOT_PASSWORD" && mc mb --ignore-existing local/leafgrow
    environment: *minio-credentials
    depends_on:
      minio:
        condition: service_healthy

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
    depends_on:
      migrate:
        condition: service_completed_successfully
      bucket:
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
    stop_grace_period: 10m
    depends_on:
      migrate:
        condition: service_completed_successfully
      bucket:
        condition: service_completed_successfully
      redis:
        condition: service_healthy

  beat:
    build: .
    command: ["leafgrow", "beat", "--schedule", "/data/celerybeat-schedule"]
    environment: *leafgrow-env
    depends_on:
      redis:
        condition: service_healthy

volumes:
  pgdata:
  redisdata:
  miniodata:
