# The project's image: every EgoPressure service runs from it (infra/compose.yaml
# picks the command). Build from the repository root:
#   docker build -f infra/Dockerfile -t egopressure .
# Configuration comes from the environment at run time; the image holds no
# credentials and no lab settings.
FROM python:3.11-slim-bookworm

ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV PIP_NO_CACHE_DIR=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PREFECT_SERVER_ANALYTICS_ENABLED=false

# libglib2.0-0: OpenCV; curl: manual health probes; tini: signal forwarding and zombie reaping.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libglib2.0-0 curl tini \
 && rm -rf /var/lib/apt/lists/*

# torch first, pinned (the project never lets a resolver pick another build; see pyproject.toml).
RUN pip install --index-url "${TORCH_INDEX}" torch==2.14.1 torchvision==0.29.1

WORKDIR /app
COPY pyproject.toml README.md ./
COPY egopressure ./egopressure
COPY tasks ./tasks
COPY flows ./flows
COPY deployments ./deployments
COPY prefect.yaml ./
# psycopg2-binary: MLflow's PostgreSQL backend (Prefect brings asyncpg).
RUN pip install ".[orchestration]" psycopg2-binary==2.9.13

RUN useradd --create-home --uid 1000 egopressure \
 && mkdir -p /data /mlflow-artifacts && chown egopressure /data /mlflow-artifacts
USER egopressure

ENTRYPOINT ["tini", "--"]
CMD ["egopressure", "--help"]
