# LESV scaled out on one laptop: PostgreSQL (the job queue), MinIO (the S3-compatible
# volume store), one query server and two workers.
#   docker build -f deploy/Dockerfile -t lesv .
#   docker compose -f deploy/compose/compose.yaml up
# Scenes to fuse go in deploy/compose/inbox/ (mounted read-only at /inbox); then
#   lesv jobs --server http://127.0.0.1:50051 submit /inbox/room --scene-id room --watch
# Plain text and no tokens: loopback only (the ports are published on 127.0.0.1).
name: lesv
services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: lesv
      POSTGRES_PASSWORD: lesv-laptop
      POSTGRES_DB: lesv
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "lesv"]
      interval: 2s
      retries: 30
  s3:
    image: minio/minio:latest
    command: ["server", "/store"]
    environment:
      MINIO_ROOT_USER: lesv
      MINIO_ROOT_PASSWORD: lesv-laptop
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 2s
      retries: 30
  bucket:
    # Makes the bucket once, then exits.
    image: minio/mc:latest
    depends_on:
      s3: {condition: service_healthy}
    entrypoint: ["/bin/sh", "-c", "mc alias set s3 http://s3:9000 lesv lesv-laptop && mc mb --ignore-existing s3/lesv-volumes"]
  server:
    image: lesv:latest
    command: ["serve", "--addr", "0.0.0.0:50051", "--insecure", "--no-workers", "--allow-root", "/inbox"]
    environment: &lesv-env
      LESV_DATA: /data
      LESV_JOB_QUEUE: postgres://lesv:lesv-laptop@postgres:5432/lesv
      LESV_VOLUME_STORE: s3://lesv-volumes/laptop
      LESV_S3_ENDPOINT: http://s3:9000
      AWS_ACCESS_KEY_ID: lesv
      AWS_SECRET_ACCESS_KEY: lesv-laptop
      AWS_REGION: us-east-1
    ports: ["127.0.0.1:50051:50051"]
    volumes:
      - ./inbox:/inbox:ro
    depends_on: &lesv-deps
      postgres: {condition: service_healthy}
      bucket: {condition: service_completed_successfully}
  worker:
    image: lesv:latest
    command: ["worker", "--allow-root", "/inbox", "--max-running-jobs", "1"]
    environment: *lesv-env
    deploy:
      replicas: 2
    volumes:
      - ./inbox:/inbox:ro
    depends_on: *lesv-deps
