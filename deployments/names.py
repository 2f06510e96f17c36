"""Names shared by the service's flows, `serve`, `prefect.yaml` and the CLI
(kept in a module that imports nothing, so the light flows stay light)."""

DEPLOYMENT = "egopressure"
"""The deployment name of every service flow: `<flow name>/egopressure`."""
PROCESS_DEPLOYMENT = f"process-session/{DEPLOYMENT}"
WATCHER_DEPLOYMENT = f"inbox-watcher/{DEPLOYMENT}"
RERUN_DEPLOYMENT = f"rerun-session/{DEPLOYMENT}"
BACKFILL_DEPLOYMENT = f"backfill/{DEPLOYMENT}"
CONFIG_ENV = "EGOPRESSURE_CONFIG"
"""Environment variable naming the service's config YAML; `deployments.service_flows`
reads it at import to bind `process_session` to the service's task runner."""
