# The service's deployments for a Prefect work pool: the same four flows that
# `make serve` / `egopressure serve` serve from one process (docs/operations.md).
#
#   prefect work-pool create egopressure --type process    # or let the worker create it
#   prefect worker start --pool egopressure                 # where the code and data are
#   prefect --no-prompt deploy --all                        # from the repository root
#
# `prefect deploy` fills {{ $NAME }} from its environment: EGOPRESSURE_CODE_DIR
# (the repository or image folder the worker runs the flows from),
# EGOPRESSURE_INBOX and EGOPRESSURE_WORKSPACE. The worker's environment needs
# PREFECT_API_URL, MLFLOW_TRACKING_URI and EGOPRESSURE_CONFIG (the lab's config
# YAML: stage settings and runtime.dask_address); infra/compose.yaml sets all.

name: egopressure
prefect-version: 3.9.1

build: null
push: null
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $EGOPRESSURE_CODE_DIR }}"

deployments:
  - name: egopressure
    entrypoint: deployments.watcher.inbox_watcher
    description: Start one process-session run per new complete session in the inbox, never twice.
    tags: [egopressure]
    schedules:
      - interval: 60
    parameters:
      inbox: "{{ $EGOPRESSURE_INBOX }}"
      workspace: "{{ $EGOPRESSURE_WORKSPACE }}"
      settle_seconds: 10
    work_pool:
      name: egopressure

  - name: egopressure
    entrypoint: deployments.service_flows.process_session_service
    description: Process one raw session into the workspace store (stages cached on their keys).
    tags: [egopressure]
    parameters:
      workspace: "{{ $EGOPRESSURE_WORKSPACE }}"
    work_pool:
      name: egopressure

  - name: egopressure
    entrypoint: deployments.service_flows.rerun_session
    description: Re-process a session with --set overrides; only the stages whose key changed run.
    tags: [egopressure]
    parameters:
      workspace: "{{ $EGOPRESSURE_WORKSPACE }}"
    work_pool:
      name: egopressure

  - name: egopressure
    entrypoint: deployments.service_flows.backfill
    description: Re-process every session of the workspace with a new config version, max_concurrent at once.
    tags: [egopressure]
    parameters:
      workspace: "{{ $EGOPRESSURE_WORKSPACE }}"
      max_concurrent: 2
    work_pool:
      name: egopressure
