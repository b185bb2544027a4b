# PickScan deployment: Prefect server + PostgreSQL + PickScan process workers (+ an on-demand CLI).
#
#   docker compose -f docker/compose.yaml up -d          # dashboard: http://localhost:4200
#
# Every ${VAR:-default} below can be set in docker/.env (next to this file) or in the shell;
# see docker/README.md for the list.

name: pickscan

x-pickscan: &pickscan
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: ${PICKSCAN_IMAGE:-pickscan:latest}
  environment:
    PREFECT_API_URL: http://server:4200/api
    # Task results and cache records on the shared data volume, so that every worker (and the CLI)
    # reuses cached steps and they survive container restarts.
    PREFECT_RESULTS_LOCAL_STORAGE_PATH: /data/prefect-results
    PREFECT_SERVER_ANALYTICS_ENABLED: "false"
    DO_NOT_TRACK: "1"
  volumes:
    - pickscan-data:/data
    - ${PICKSCAN_SHARED_DIR:-../../shared}:/shared:ro

services:
  postgres:
    image: ${POSTGRES_IMAGE:-postgres:16-bookworm}
    restart: unless-stopped
    environment:
      POSTGRES_USER: ${POSTGRES_USER:-prefect}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-prefect}
      POSTGRES_DB: ${POSTGRES_DB:-prefect}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U \"$${POSTGRES_USER}\" -d \"$${POSTGRES_DB}\""]
      interval: 5s
      timeout: 5s
      retries: 10
      start_period: 10s

  server:
    image: ${PREFECT_IMAGE:-prefecthq/prefect:3-python3.11}
    restart: unless-stopped
    command: prefect server start --host 0.0.0.0
    depends_on:
      postgres:
        condition: service_healthy
    environment:
      PREFECT_API_DATABASE_CONNECTION_URL: postgresql+asyncpg://${POSTGRES_USER:-prefect}:${POSTGRES_PASSWORD:-prefect}@postgres:5432/${POSTGRES_DB:-prefect}
      # The address the browser uses for the API; change it when the dashboard is opened from
      # another machine (for example http://my-host:4200/api).
      PREFECT_UI_API_URL: ${PREFECT_UI_API_URL:-http://localhost:${PREFECT_PORT:-4200}/api}
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
      DO_NOT_TRACK: "1"
    ports:
      - "${PREFECT_BIND_ADDRESS:-127.0.0.1}:${PREFECT_PORT:-4200}:4200"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:4200/api/health', timeout=5)"]
      interval: 10s
      timeout: 10s
      retries: 12
      start_period: 30s

  # One-shot: creates the work pool if it does not exist yet, then exits.
  init:
    image: ${PREFECT_IMAGE:-prefecthq/prefect:3-python3.11}
    depends_on:
      server:
        condition: service_healthy
    environment:
      PREFECT_API_URL: http://server:4200/api
      DO_NOT_TRACK: "1"
    command:
      - sh
      - -c
      - prefect work-pool inspect "${PICKSCAN_WORK_POOL:-pickscan}" >/dev/null 2>&1 || prefect work-pool create "${PICKSCAN_WORK_POOL:-pickscan}" --type process
    restart: "no"

  worker:
    <<: *pickscan
    restart: unless-stopped
    init: true
    depends_on:
      server:
        condition: service_healthy
      init:
        condition: service_completed_successfully
    entrypoint: ["prefect"]
    command: ["worker", "start", "--pool", "${PICKSCAN_WORK_POOL:-pickscan}", "--type", "process", "--limit", "${PICKSCAN_WORKER_LIMIT:-1}"]

  # The CLI against the same server and volumes; not started by `up`:
  #   docker compose -f docker/compose.yaml run --rm cli info /data/scan.zarr
  cli:
    <<: *pickscan
    profiles: ["cli"]
    depends_on:
      server:
        condition: service_healthy

volumes:
  postgres-data:
  pickscan-data:
