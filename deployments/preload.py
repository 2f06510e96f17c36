"""`dask worker --preload deployments.preload`: import, once at worker start,
everything a stage task needs (the task wrappers, MLflow's client, every
stage's library module), so the first task of a flow run does not pay
seconds of imports on each worker. Generic over `egopressure.stages.registry.STAGES`."""

import importlib

import mlflow.tracking  # noqa: F401  (tasks log through MlflowClient)

import tasks.stages  # noqa: F401
from egopressure.stages.registry import STAGES

for _entry in STAGES.values():
    importlib.import_module(_entry.run.split(":")[0])
