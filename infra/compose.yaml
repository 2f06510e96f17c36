# EgoPressure on a small lab server: `docker compose -f infra/compose.yaml up -d`
# (docs/operations.md, "On a lab server").
#
#   postgres          Prefect's and MLflow's databases (created by postgres/init.sql)
#   prefect-server    UI + API             http://${BIND_ADDRESS}:4200
#   mlflow            tracking server      http://${BIND_ADDRESS}:5000, artifacts in the mlflow-artifacts volume
#   dask-scheduler    tcp://dask-scheduler:8786, dashboard http://${BIND_ADDRESS}:8787/status
#   dask-worker       stage tasks (scale with `--scale dask-worker=N`)
#   prefect-worker    runs the flow runs of the "egopressure" process work pool
#   inbox-observer    emits egopressure.session.complete when a session lands in the inbox
#                     (the 60 s inbox-watcher deployment stays the fallback)
#   deploy            one-shot: applies the failure automations (zombie runs -> Crashed, and
#                     notifications to EGOPRESSURE_WEBHOOK_URL) and registers prefect.yaml's deployments
#
# Configuration is environment only: nothing secret lives in this file or the
# image. Required: POSTGRES_PASSWORD. Optional (defaults in ${...:-...}):
# POSTGRES_USER, EGOPRESSURE_DATA (host folder with inbox/, workspace/,
# config/lab.yaml), BIND_ADDRESS (127.0.0.1: reach the UIs through an SSH
# tunnel or a reverse proxy; 0.0.0.0 only on a trusted network),
# DASK_WORKER_PROCS, DASK_WORKER_MEMORY, EGOPRESSURE_WEBHOOK_URL (failure
# notifications; none: no notifications). infra/lab.env.example lists them.
#
# The image builds offline: `make wheelhouse` first (on a machine with registry
# access), and the base images (python:3.11-slim-bookworm, postgres:16-bookworm)
# loaded; the build itself runs with no network (build.network: none).

name: egopressure

x-app: &app
  image: egopressure:${EGOPRESSURE_VERSION:-latest}
  build:
    context: ..
    dockerfile: infra/Dockerfile
    network: none  # every package comes from wheelhouse/ (`make wheelhouse`); the build reaches nothing
  init: true  # signal forwarding and zombie reaping (Docker's own init; the image has none)
  restart: unless-stopped
  volumes:
    - ${EGOPRESSURE_DATA:-./data}:/data

x-client-env: &client-env
  PREFECT_API_URL: http://prefect-server:4200/api
  PREFECT_SERVER_ANALYTICS_ENABLED: "false"
  PREFECT_CLIENT_MAX_RETRIES: "7"  # running flows outlive a server restart of a few minutes
  MLFLOW_TRACKING_URI: http://mlflow:5000
  EGOPRESSURE_CONFIG: /data/config/lab.yaml
  EGOPRESSURE_CODE_DIR: /app

services:
  postgres:
    image: postgres:16-bookworm
    restart: unless-stopped
    environment:
      POSTGRES_USER: ${POSTGRES_USER:-egopressure}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in the environment}
      POSTGRES_DB: prefect
    volumes:
      - postgres-data:/var/lib/postgresql/data
      - ./postgres/init.sql:/docker-entrypoint-initdb.d/init.sql:ro
    command: ["postgres", "-c", "max_connections=200"]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U $${POSTGRES_USER} -d prefect"]
      interval: 10s
      timeout: 5s
      retries: 10

  prefect-server:
    <<: *app
    command: ["prefect", "server", "start", "--host", "0.0.0.0", "--port", "4200"]
    environment:
      PREFECT_API_DATABASE_CONNECTION_URL: postgresql+asyncpg://${POSTGRES_USER:-egopressure}:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in the environment}@postgres:5432/prefect
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
      PREFECT_UI_API_URL: http://${BIND_ADDRESS:-127.0.0.1}:4200/api
      PREFECT_UI_URL: http://${BIND_ADDRESS:-127.0.0.1}:4200  # run links in failure notifications
      PREFECT_SERVER_SERVICES_TRIGGERS_ENABLED: "true"  # automations (triggers + actions)
      # concurrency-slot leases on disk: a server restart keeps them, a dead run's lease expires
      PREFECT_SERVER_CONCURRENCY_LEASE_STORAGE: prefect.server.concurrency.lease_storage.filesystem
      PREFECT_HOME: /data/prefect-server
      PREFECT_SERVER_DEPLOYMENTS_CONCURRENCY_SLOT_WAIT_SECONDS: "10"  # a queued session starts <= 10 s after a slot frees
    ports:
      - ${BIND_ADDRESS:-127.0.0.1}:4200:4200
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:4200/api/health', timeout=5)"]
      interval: 15s
      timeout: 10s
      retries: 10
      start_period: 60s

  mlflow:
    <<: *app
    command: ["mlflow", "server", "--host", "0.0.0.0", "--port", "5000", "--workers", "2",
              "--artifacts-destination", "/mlflow-artifacts"]
    environment:
      MLFLOW_BACKEND_STORE_URI: postgresql://${POSTGRES_USER:-egopressure}:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in the environment}@postgres:5432/mlflow
      # The GenAI job runner (eight processes) is not used by this platform.
      MLFLOW_SERVER_ENABLE_JOB_EXECUTION: "false"
    volumes:
      - mlflow-artifacts:/mlflow-artifacts
    ports:
      - ${BIND_ADDRESS:-127.0.0.1}:5000:5000
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:5000/health', timeout=5)"]
      interval: 15s
      timeout: 10s
      retries: 10
      start_period: 60s

  dask-scheduler:
    <<: *app
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--dashboard-address", ":8787"]
    ports:
      - ${BIND_ADDRESS:-127.0.0.1}:8787:8787
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8787/health', timeout=5)"]
      interval: 15s
      timeout: 10s
      retries: 10

  dask-worker:
    <<: *app
    command: ["dask", "worker", "tcp://dask-scheduler:8786", "--nworkers", "${DASK_WORKER_PROCS:-2}", "--nthreads", "1",
              "--memory-limit", "${DASK_WORKER_MEMORY:-8GiB}", "--dashboard-address", ":8789",
              "--preload", "deployments.preload"]
    environment:
      <<: *client-env
      DASK_DISTRIBUTED__WORKER__PROFILE__INTERVAL: 100ms  # flows/runtime.py WORKER_PROFILE_INTERVAL
    depends_on:
      dask-scheduler:
        condition: service_healthy
      prefect-server:
        condition: service_healthy
    healthcheck:
      # --nworkers > 1 gives each worker its own dashboard port from 8789 up; the first answers.
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8789/health', timeout=5)"]
      interval: 30s
      timeout: 10s
      retries: 5
      start_period: 60s

  prefect-worker:
    <<: *app
    command: ["prefect", "worker", "start", "--pool", "egopressure", "--type", "process", "--with-healthcheck"]
    working_dir: /app
    environment:
      <<: *client-env
      PREFECT_WORKER_WEBSERVER_HOST: 127.0.0.1
      PREFECT_WORKER_WEBSERVER_PORT: "8080"
      PREFECT_FLOWS_HEARTBEAT_FREQUENCY: "30"  # heartbeats for zombie detection (deployments/automations.py)
    depends_on:
      prefect-server:
        condition: service_healthy
      mlflow:
        condition: service_healthy
      dask-scheduler:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/health', timeout=5)"]
      interval: 30s
      timeout: 10s
      retries: 5
      start_period: 60s

  inbox-observer:
    <<: *app
    # No health probe: it serves no port. Docker restarts it if it exits, and the
    # inbox-watcher deployment's 60 s scan starts whatever it missed meanwhile.
    command: ["python", "-m", "deployments.watcher", "--inbox", "/data/inbox", "--workspace", "/data/workspace",
              "--settle", "10"]
    working_dir: /app
    environment:
      <<: *client-env
      EGOPRESSURE_WORKSPACE: /data/workspace
    depends_on:
      prefect-server:
        condition: service_healthy

  deploy:
    <<: *app
    restart: "no"
    command: ["sh", "-c", "python -m deployments.automations apply && prefect --no-prompt deploy --all"]
    working_dir: /app
    environment:
      <<: *client-env
      EGOPRESSURE_INBOX: /data/inbox
      EGOPRESSURE_WORKSPACE: /data/workspace
      EGOPRESSURE_WEBHOOK_URL: ${EGOPRESSURE_WEBHOOK_URL:-}
    depends_on:
      prefect-worker:  # it creates the work pool the deployments name
        condition: service_healthy

volumes:
  postgres-data:
  mlflow-artifacts:
