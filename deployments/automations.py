"""Failure handling by Prefect itself: flow-run heartbeats, zombie detection
and a notification when a flow run fails or crashes.

Two server-side automations, defined here once and used by `make serve`
(`deployments/service.py` runs `python -m deployments.automations apply`) and
by a work-pool deployment (the same command, or `prefect automation create
--from-file infra/automations.yaml`, which this module writes):

- **zombie detection** (`ZOMBIE_AUTOMATION`, Prefect's documented "detect
  zombie flows" recipe): every flow run emits a `prefect.flow-run.heartbeat`
  event every `PREFECT_FLOWS_HEARTBEAT_FREQUENCY` seconds from a thread of its
  process (`prefect.flow_engine._send_heartbeats`; 30 s is Prefect's minimum).
  A proactive trigger expects, per flow run, another heartbeat or a terminal
  state event within `within_s` seconds of the last heartbeat; when none
  comes (the process was SIGKILLed, its machine or container died, the OOM
  killer struck), the action sets the run to Crashed. Only runs of
  deployments are watched (`match_related` role `deployment`): their runner
  or worker gets `heartbeat_env()`, whereas an ad-hoc `egopressure process`
  pointed at the server keeps Prefect's default heartbeat (180 s) and would
  otherwise be crashed while alive.
- **notification** (`NOTIFY_AUTOMATION`): a reactive trigger on
  `prefect.flow-run.Failed` / `prefect.flow-run.Crashed` sends, through a
  `CustomWebhookNotificationBlock` (`WEBHOOK_BLOCK`) that POSTs JSON
  `{"subject": ..., "body": ...}` to the lab's URL, a body naming the flow
  run, its flow, state, state message and its page in the UI
  (`flow_run|ui_url`: the *server's* `PREFECT_UI_URL` must be set for the
  link). Without a webhook URL there is no notification automation (an
  existing one is removed).

`apply` is idempotent: it looks automations up by name, updates the first
and deletes any duplicates (e.g. left by `prefect automation create`, which
always creates), so re-running `make serve` never adds a third.

```
python -m deployments.automations apply [--webhook-url URL] [--within 120]   # PREFECT_API_URL must be set
python -m deployments.automations write infra/automations.yaml               # regenerate the file
```
"""

from __future__ import annotations

import argparse
import os
import sys
from datetime import timedelta
from pathlib import Path
from typing import TYPE_CHECKING, Any
from uuid import UUID

if TYPE_CHECKING:
    from prefect.events.schemas.automations import AutomationCore

HEARTBEAT_SECONDS = 30
"""Seconds between a flow run's heartbeat events: Prefect's minimum
(`prefect.flow_engine.MINIMUM_HEARTBEAT_INTERVAL`; the setting rejects less)."""
ZOMBIE_WITHIN_SECONDS = 120
"""Seconds without a heartbeat (or terminal state) after the last heartbeat
before a Running flow run is marked Crashed: four heartbeats, so a loaded
machine or a Prefect server restart of up to ~90 s does not crash live runs."""

ZOMBIE_AUTOMATION = "egopressure-crash-zombie-flow-runs"
NOTIFY_AUTOMATION = "egopressure-notify-failed-flow-runs"
WEBHOOK_BLOCK = "egopressure-failure-webhook"
"""Name of the `CustomWebhookNotificationBlock` document the notification sends through."""
WEBHOOK_ENV = "EGOPRESSURE_WEBHOOK_URL"
"""Environment variable with the lab's webhook URL (`--webhook-url` overrides it)."""
DEFAULT_FILE = Path(__file__).resolve().parent.parent / "infra" / "automations.yaml"

CRASH_MESSAGE = "Flow run marked as crashed: no heartbeat for {within} s (its process or machine died)"
TERMINAL_EVENTS = ("prefect.flow-run.Completed", "prefect.flow-run.Failed", "prefect.flow-run.Cancelled",
                   "prefect.flow-run.Crashed")
NOTIFY_SUBJECT = "EgoPressure: flow run {{ flow_run.name }} {{ flow_run.state.name }}"
NOTIFY_BODY = (
    "Flow run {{ flow_run.name }} (flow {{ flow.name }}, id {{ flow_run.id }}) entered state "
    "{{ flow_run.state.name }}.\n"
    "Message: {{ flow_run.state.message }}\n"
    "Tags: {{ flow_run.tags | join(', ') }}\n"
    "Run: {{ flow_run|ui_url }}"
)
"""Jinja template the server renders (`prefect.server.events.actions.SendNotification`)."""


def heartbeat_env(heartbeat_s: int = HEARTBEAT_SECONDS) -> dict[str, str]:
    """Environment that makes every flow run started by a process (runner,
    worker) emit a heartbeat event every `heartbeat_s` seconds."""
    if heartbeat_s < 30:
        raise ValueError(f"heartbeat interval {heartbeat_s} s: PREFECT_FLOWS_HEARTBEAT_FREQUENCY must be >= 30 s "
                         "(Prefect's minimum)")
    return {"PREFECT_FLOWS_HEARTBEAT_FREQUENCY": str(int(heartbeat_s))}


def zombie_automation(within_s: int = ZOMBIE_WITHIN_SECONDS,
                      heartbeat_s: int = HEARTBEAT_SECONDS) -> AutomationCore:
    """Mark a deployment's flow run Crashed when it sent no heartbeat (nor a
    terminal state) for `within_s` seconds after its last heartbeat."""
    from prefect.client.schemas.objects import StateType
    from prefect.events.actions import ChangeFlowRunState
    from prefect.events.schemas.automations import AutomationCore, EventTrigger, Posture

    if within_s <= heartbeat_s:
        raise ValueError(f"zombie window within_s={within_s} s must exceed the heartbeat interval "
                         f"{heartbeat_s} s, or live runs are crashed")
    return AutomationCore(
        name=ZOMBIE_AUTOMATION,
        description=(f"Prefect's zombie-flow recipe: a deployment's Running flow run with no heartbeat for "
                     f"{within_s} s (heartbeats every {heartbeat_s} s) is set to Crashed; the inbox watcher "
                     "then puts a process-session run back to Scheduled. Written by deployments/automations.py."),
        trigger=EventTrigger(
            after={"prefect.flow-run.heartbeat"},
            expect={"prefect.flow-run.heartbeat", *TERMINAL_EVENTS},
            match={"prefect.resource.id": ["prefect.flow-run.*"]},
            match_related={"prefect.resource.role": "deployment"},
            for_each={"prefect.resource.id"},
            posture=Posture.Proactive,
            threshold=1,
            within=timedelta(seconds=within_s),
        ),
        actions=[ChangeFlowRunState(state=StateType.CRASHED, message=CRASH_MESSAGE.format(within=within_s))],
    )


def notification_automation(block_document_id: UUID) -> AutomationCore:
    """Send the notification block `block_document_id` a message for every
    flow run that enters Failed or Crashed."""
    from prefect.events.actions import SendNotification
    from prefect.events.schemas.automations import AutomationCore, EventTrigger, Posture

    return AutomationCore(
        name=NOTIFY_AUTOMATION,
        description="Notify the lab's webhook of every flow run that fails or crashes. "
                    "Written by deployments/automations.py.",
        trigger=EventTrigger(
            expect={"prefect.flow-run.Failed", "prefect.flow-run.Crashed"},
            match={"prefect.resource.id": ["prefect.flow-run.*"]},
            for_each={"prefect.resource.id"},
            posture=Posture.Reactive,
            threshold=1,
            within=timedelta(0),
        ),
        actions=[SendNotification(block_document_id=block_document_id, subject=NOTIFY_SUBJECT, body=NOTIFY_BODY)],
    )


def save_webhook_block(url: str) -> UUID:
    """Create or overwrite the `WEBHOOK_BLOCK` document that POSTs
    `{"subject", "body"}` as JSON to `url`; returns its (stable) id."""
    from prefect.blocks.notifications import CustomWebhookNotificationBlock

    if not url.startswith(("http://", "https://")):
        raise ValueError(f"webhook URL {url!r} (--webhook-url / {WEBHOOK_ENV}) must start with http:// or https://")
    block = CustomWebhookNotificationBlock(name=WEBHOOK_BLOCK, url=url, method="POST",
                                           json_data={"subject": "{{subject}}", "body": "{{body}}"})
    return block.save(WEBHOOK_BLOCK, overwrite=True, _sync=True)  # sync even where a loop runs (Playwright's)


def apply_automation(automation: AutomationCore) -> str:
    """Create `automation`, or update the one of the same name and delete its
    duplicates. Returns what was done ("created", "updated", "updated, N duplicates removed")."""
    from prefect.client.orchestration import get_client

    with get_client(sync_client=True) as client:
        existing = client.read_automations_by_name(automation.name)
        if not existing:
            client.create_automation(automation)
            return "created"
        keep, *duplicates = sorted(existing, key=lambda a: str(a.id))
        client.update_automation(keep.id, automation)
        for dup in duplicates:
            client.delete_automation(dup.id)
        return f"updated, {len(duplicates)} duplicates removed" if duplicates else "updated"


def remove_automation(name: str) -> int:
    """Delete every automation named `name`; returns how many."""
    from prefect.client.orchestration import get_client

    with get_client(sync_client=True) as client:
        found = client.read_automations_by_name(name)
        for a in found:
            client.delete_automation(a.id)
        return len(found)


def apply(webhook_url: str | None, within_s: int = ZOMBIE_WITHIN_SECONDS,
          heartbeat_s: int = HEARTBEAT_SECONDS) -> list[str]:
    """Make the server's automations match the arguments (idempotent):
    zombie detection always, the notification only with `webhook_url`.
    Returns one line per automation for the operator."""
    lines = [f"automation {ZOMBIE_AUTOMATION}: {apply_automation(zombie_automation(within_s, heartbeat_s))} "
             f"(Crashed after {within_s} s without a heartbeat)"]
    if webhook_url:
        block_id = save_webhook_block(webhook_url)
        lines.append(f"automation {NOTIFY_AUTOMATION}: {apply_automation(notification_automation(block_id))} "
                     f"(Failed/Crashed flow runs -> {webhook_url})")
    else:
        removed = remove_automation(NOTIFY_AUTOMATION)
        lines.append(f"no webhook URL (--webhook-url / {WEBHOOK_ENV}): no failure notifications"
                     + (f" ({removed} earlier notification automation removed)" if removed else ""))
    return lines


# -- the file for `prefect automation create --from-file`

FILE_HEADER = """\
# Generated by `python -m deployments.automations write` from deployments/automations.py: do not edit,
# change the code and regenerate (tests/deployments/test_automations.py checks the two agree).
#
# Zombie detection for a work-pool deployment: the worker must run flows with heartbeats,
#   PREFECT_FLOWS_HEARTBEAT_FREQUENCY={heartbeat}
# and the server's triggers service must be on (PREFECT_SERVER_SERVICES_TRIGGERS_ENABLED, default true).
# Idempotent (updates, removes duplicates; adds the webhook notification):
#   python -m deployments.automations apply [--webhook-url URL]
# Once, on a server that has none yet (Prefect's CLI always creates, never updates):
#   prefect automation create --from-file infra/automations.yaml
# The failure notification is not in this file: it needs the id of a webhook block on that server.
"""


def automations_document(within_s: int = ZOMBIE_WITHIN_SECONDS, heartbeat_s: int = HEARTBEAT_SECONDS) -> dict:
    """The `{"automations": [...]}` document `prefect automation create --from-file` reads."""
    doc = zombie_automation(within_s, heartbeat_s).model_dump(mode="json")
    for key in ("after", "expect", "for_each"):  # sets: sorted, so the file is the same on every write
        doc["trigger"][key] = sorted(doc["trigger"][key])
    return {"automations": [doc]}


def render_file(within_s: int = ZOMBIE_WITHIN_SECONDS, heartbeat_s: int = HEARTBEAT_SECONDS) -> str:
    import yaml

    body = yaml.safe_dump(automations_document(within_s, heartbeat_s), sort_keys=True, default_flow_style=False)
    return FILE_HEADER.format(heartbeat=heartbeat_s) + body


def load_file(path: str | os.PathLike = DEFAULT_FILE) -> list[AutomationCore]:
    """The automations of a file in `render_file`'s format, validated as Prefect does."""
    import yaml
    from prefect.events.schemas.automations import AutomationCore

    data: Any = yaml.safe_load(Path(path).read_text())
    if not isinstance(data, dict) or not isinstance(data.get("automations"), list):
        raise ValueError(f"{path}: expected a mapping with an 'automations' list")
    out = []
    for i, item in enumerate(data["automations"]):
        try:
            out.append(AutomationCore.model_validate(item))
        except Exception as exc:  # pydantic's error names the field
            raise ValueError(f"{path}: automations[{i}]: {exc}") from exc
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deployments.automations", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    a = sub.add_parser("apply", help="create/update the automations on the server PREFECT_API_URL names")
    a.add_argument("--webhook-url", default=os.environ.get(WEBHOOK_ENV) or None,
                   help=f"where failure notifications go (default ${WEBHOOK_ENV}; none: no notifications)")
    a.add_argument("--within", type=int, default=ZOMBIE_WITHIN_SECONDS,
                   help="seconds without a heartbeat before a running flow run is marked Crashed")
    a.add_argument("--heartbeat", type=int, default=HEARTBEAT_SECONDS,
                   help="the flows' PREFECT_FLOWS_HEARTBEAT_FREQUENCY, seconds (for the check and description)")
    w = sub.add_parser("write", help="write the automations file for `prefect automation create --from-file`")
    w.add_argument("path", type=Path, nargs="?", default=DEFAULT_FILE)
    args = p.parse_args(argv)
    if args.command == "write":
        args.path.write_text(render_file())
        print(f"wrote {args.path}")
        return 0
    from prefect.settings import PREFECT_API_URL

    if not PREFECT_API_URL.value():
        print("deployments.automations apply: PREFECT_API_URL is not set (automations live on a Prefect server)",
              file=sys.stderr)
        return 1
    try:
        for line in apply(args.webhook_url, args.within, args.heartbeat):
            print(line)
    except ValueError as exc:
        print(f"deployments.automations apply: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
