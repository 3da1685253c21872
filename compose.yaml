# The scaled-out form: Redis (broker and job records), two API replicas behind a small
# proxy, training workers, and one shared volume (the model store and the staged uploads).
#
#   docker compose up --build --scale worker=2     # http://127.0.0.1:8000
#
# Any replica answers any request; a model trained by any worker is served by every
# replica (docs/SCALING.md).
x-splatpose: &splatpose
  build: .
  image: splatpose
  volumes:
    - splatpose-data:/var/lib/splatpose
  environment: &env
    SPLATPOSE_JOB_ENGINE: celery
    SPLATPOSE_BROKER_URL: redis://redis:6379/0
    SPLATPOSE_MODEL_DIR: /var/lib/splatpose/models
    SPLATPOSE_JOB_DIR: /var/lib/splatpose/jobs
    SPLATPOSE_MAX_LOADED_MODELS: "20"
    SPLATPOSE_STORE_POLL_S: "2"
    SPLATPOSE_WORKER_LOST_S: "30"
  depends_on:
    redis:
      condition: service_healthy
  restart: unless-stopped

services:
  redis:
    image: redis:7-bookworm
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api1:
    <<: *splatpose
    command: ["splatpose", "serve"]

  api2:
    <<: *splatpose
    command: ["splatpose", "serve"]

  worker:
    <<: *splatpose
    command: ["splatpose", "worker"]
    healthcheck:
      disable: true

  proxy:
    image: nginx:1.27-bookworm
    volumes:
      - ./deploy/nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "8000:8000"
    depends_on:
      - api1
      - api2
    restart: unless-stopped

volumes:
  splatpose-data:
  redis-data:
