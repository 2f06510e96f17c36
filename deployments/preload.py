"""`dask worker --preload deployments.preload`: import, once at worker start,
everything a stage task needs (the task wrappers, MLflow's client, and,
through the registry `egopressure.stages.registry`, every stage's adapter
and the algorithm modules it imports), so the first task of a flow run does
not pay seconds of imports on each worker."""

import mlflow.tracking  # noqa: F401  (tasks log through MlflowClient)

import tasks.stages  # noqa: F401  (it imports the registry, and the registry every adapter)
