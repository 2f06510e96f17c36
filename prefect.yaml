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
# The worker also needs PREFECT_FLOWS_HEARTBEAT_FREQUENCY=30 (flow-run heartbeats), and the
# server the automations: `python -m deployments.automations apply [--webhook-url URL]`
# (idempotent; zombie runs -> Crashed, failure notifications), see infra/automations.yaml.
# Event-driven intake: `python -m deployments.watcher --inbox I --workspace W` emits
# egopressure.session.complete, which process-session's trigger below turns into a run.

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
    description: Process one raw session into the workspace store (stages cached on their keys), at most 2 at once.
    tags: [egopressure]
    parameters:
      workspace: "{{ $EGOPRESSURE_WORKSPACE }}"
    # What `egopressure serve --max-runs 2` sets (deployments/serve.py, process_session_options): at most
    # 2 runs Pending or Running at once, server-wide; further runs (inbox, trigger, backfill) wait as
    # Scheduled "AwaitingConcurrencySlot" and start when a slot frees.
    concurrency_limit:
      limit: 2
      collision_strategy: ENQUEUE
    # deployments/watcher.py session_complete_trigger: a run per egopressure.session.complete event of this
    # workspace (EGOPRESSURE_WORKSPACE must be the absolute path the emitter resolves). The event comes from the
    # inbox observer (`python -m deployments.watcher`); the watcher's scan stays the fallback.
    triggers:
      - type: event
        name: "process-session on egopressure.session.complete ({{ $EGOPRESSURE_WORKSPACE }})"
        enabled: true
        expect: [egopressure.session.complete]
        match:
          prefect.resource.id: "egopressure.session.*"
          egopressure.workspace: "{{ $EGOPRESSURE_WORKSPACE }}"
        parameters:
          session_dir: "{{ event.payload.session_dir }}"
          content_key: "{{ event.payload.content_key }}"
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
    description: Re-process every session of the workspace with a new config version (all submitted at once; process-session's limit queues them).
    tags: [egopressure]
    parameters:
      workspace: "{{ $EGOPRESSURE_WORKSPACE }}"
    work_pool:
      name: egopressure
