# The project's image: every EgoPressure service runs from it (infra/compose.yaml
# picks the command). It builds with no network: every Python package comes from
# the wheelhouse that `make wheelhouse` prepares on a machine with registry
# access (docs/operations.md, "On a lab server"), nothing from apt. From the
# repository root, with wheelhouse/ there and the base image loaded:
#   docker build --network none -f infra/Dockerfile -t egopressure .
# RUN --mount needs BuildKit (Docker's default builder since 23.0). There is
# deliberately no `# syntax=` line: it would pull a frontend image at build time.
# Configuration comes from the environment at run time; the image holds no
# credentials and no lab settings. Signals and zombies: compose's `init: true`
# (or `docker run --init`), since no init binary can be fetched offline.
FROM python:3.11-slim-bookworm

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PREFECT_SERVER_ANALYTICS_ENABLED=false

# Third-party wheels first, so their layer survives code edits: only from the
# wheelhouse (--no-index) and each checked against the lock's sha256. The lock
# pins torch==2.14.1 and torchvision==0.29.1; with no index no other build can
# come in. The wheelhouse is bind-mounted, not copied: it stays out of the image.
RUN --mount=type=bind,source=wheelhouse,target=/wheelhouse \
    pip install --no-index --find-links /wheelhouse --require-hashes -r /wheelhouse/requirements.lock

WORKDIR /app
COPY pyproject.toml README.md ./
COPY egopressure ./egopressure
COPY tasks ./tasks
COPY flows ./flows
COPY deployments ./deployments
COPY prefect.yaml ./
# The project from this tree (so the services run the build context's code), its
# build backend from the wheelhouse; its dependencies are all installed already,
# so a pyproject.toml pin the wheelhouse lacks fails here: rerun `make wheelhouse`.
# psycopg2-binary (MLflow's PostgreSQL backend; Prefect brings asyncpg) is in the lock.
RUN --mount=type=bind,source=wheelhouse,target=/wheelhouse \
    pip install --no-index --find-links /wheelhouse ".[orchestration]" \
 && pip check \
 && rm -rf build egopressure.egg-info

# The built-in models are package data (egopressure/models: manifest.json and its
# .onnx files, trained by `egopressure models build`); the build fails unless they
# are installed intact, torch is at its pins and every service's imports load.
RUN --mount=type=bind,source=scripts/check_image.py,target=/tmp/check_image.py \
    python /tmp/check_image.py --torch 2.14.1 --torchvision 0.29.1

RUN useradd --create-home --uid 1000 egopressure \
 && mkdir -p /data /mlflow-artifacts && chown egopressure /data /mlflow-artifacts
USER egopressure

CMD ["egopressure", "--help"]
