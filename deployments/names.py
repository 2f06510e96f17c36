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
SESSION_COMPLETE_EVENT = "egopressure.session.complete"
"""The Prefect event announcing an inbox session that passed the watcher's
completeness and settle checks (`deployments.watcher.emit_session_complete`);
the process-session deployment's trigger starts a run on it."""
SESSION_RESOURCE_PREFIX = "egopressure.session."
"""`prefect.resource.id` of that event: this prefix + the session id."""
WORKSPACE_LABEL = "egopressure.workspace"
"""Resource label of that event: the absolute workspace path, which the
trigger of each workspace's deployment matches (one server, several services)."""
