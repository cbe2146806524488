"""Dead flow runs: detected by Prefect's heartbeats and an automation, cleared by marking them Crashed.

    export PREFECT_FLOWS_HEARTBEAT_FREQUENCY=30       # on every worker: each flow run sends a heartbeat every 30 s
    python -m flows.dead_runs watch --within 90       # once per server: the automation below
    python -m flows.dead_runs clear FLOW_RUN_ID       # by hand, for a run that died before heartbeats were on

A flow run whose worker and process are killed (a machine lost, `kill -9`) tells the server nothing: it stays
Running, and a cancel moves it to Cancelling, where it stays too, since only its worker could finish the
cancellation. Prefect's answer (docs/v3/advanced/detect-zombie-flows.mdx) is used as it is: flow runs started
from a deployment send ``prefect.flow-run.heartbeat`` events (``PREFECT_FLOWS_HEARTBEAT_FREQUENCY``, at least
30 s; Prefect 3.9 sends one every 180 s by default), and a proactive automation marks a run Crashed when, after
a heartbeat, neither another heartbeat nor a final state arrives ``within`` seconds. Prefect never lets a
Cancelling run become Crashed, so a twin automation marks a Cancelling run Cancelled when no heartbeat follows
the cancel ``within`` seconds (a live process sends heartbeats while its worker cancels it). A run that dies
before its first heartbeat (still Pending) is left to ``clear``. A dispatching pipeline run
(flows/dispatch.py) then fails at the stage whose run crashed; a crashed trigger leaves its stage runs going,
and whatever they finish stays in the store for the next run to reuse. ``clear`` is the hand tool: it forces one
run to Crashed through Prefect's client (no heartbeat needed). docs/scale-out.md, "Dead runs", has the whole story.
"""

from __future__ import annotations

import argparse
import sys
from datetime import timedelta
from uuid import UUID

AUTOMATION_NAME = "kept: crash flow runs whose heartbeats stopped"
CANCEL_AUTOMATION_NAME = "kept: finish cancels that no worker carries out"
HEARTBEAT_ENV = "PREFECT_FLOWS_HEARTBEAT_FREQUENCY"
FINAL_EVENTS = ("prefect.flow-run.Completed", "prefect.flow-run.Failed", "prefect.flow-run.Cancelled",
                "prefect.flow-run.Crashed")
CRASH_MESSAGE = "marked Crashed: no heartbeat for {within:.0f} s (its process or worker died)"
CANCEL_MESSAGE = "marked Cancelled: no heartbeat for {within:.0f} s after the cancel (its process and worker are gone)"


def dead_run_automations(within_s: float = 90.0) -> list:
    """Prefect automations for flow runs that stopped answering, ``within_s`` seconds after their last sign of life
    (it must exceed the workers' heartbeat interval; three intervals leave room for a slow machine):

    - Prefect's documented zombie automation: after each heartbeat, expect another one or a final state, else set
      the run Crashed;
    - its twin for a cancel: after the run enters Cancelling, expect a heartbeat or a final state, else set it
      Cancelled. Prefect refuses Cancelling -> Crashed ("Cannot transition flows that are cancelling to a state
      other than Cancelled"), so the first one cannot finish such a run (the server logs that refusal once), and a
      live process keeps sending heartbeats while its worker cancels it.
    """
    from prefect.automations import Automation
    from prefect.client.schemas.objects import StateType
    from prefect.events.actions import ChangeFlowRunState
    from prefect.events.schemas.automations import EventTrigger, Posture
    from prefect.events.schemas.events import ResourceSpecification

    def trigger(after: str) -> EventTrigger:
        return EventTrigger(
            after={after},
            expect={"prefect.flow-run.heartbeat", *FINAL_EVENTS},
            match=ResourceSpecification({"prefect.resource.id": ["prefect.flow-run.*"]}),
            for_each={"prefect.resource.id"},
            posture=Posture.Proactive,
            threshold=1,
            within=timedelta(seconds=within_s),
        )

    described = f"Flow runs send a heartbeat every ${HEARTBEAT_ENV} s (set on the workers); flows/dead_runs.py"
    return [
        Automation(name=AUTOMATION_NAME, description=described, trigger=trigger("prefect.flow-run.heartbeat"),
                   actions=[ChangeFlowRunState(state=StateType.CRASHED, message=CRASH_MESSAGE.format(within=within_s))]),
        Automation(name=CANCEL_AUTOMATION_NAME, description=described, trigger=trigger("prefect.flow-run.Cancelling"),
                   actions=[ChangeFlowRunState(state=StateType.CANCELLED,
                                               message=CANCEL_MESSAGE.format(within=within_s))]),
    ]


def watch(within_s: float = 90.0) -> list[str]:
    """Create the automations on the server of ``PREFECT_API_URL``, replacing this module's earlier ones.
    Returns their ids."""
    from prefect.client.orchestration import get_client

    automations = dead_run_automations(within_s)
    with get_client(sync_client=True) as client:
        for automation in automations:
            for old in client.read_automations_by_name(automation.name):
                client.delete_automation(old.id)
    return [str(automation.create().id) for automation in automations]


def clear(flow_run_id: str, reason: str = "cleared by hand: its process and worker are gone") -> str:
    """Force one flow run (Running, Cancelling, Pending...) to Crashed. Returns the state it was in."""
    from prefect.client.orchestration import get_client
    from prefect.states import Crashed

    with get_client(sync_client=True) as client:
        run = client.read_flow_run(UUID(flow_run_id))
        before = run.state.name if run.state else "no state"
        client.set_flow_run_state(run.id, Crashed(message=reason), force=True)
    return before


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m flows.dead_runs", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    w = sub.add_parser("watch", help="create the automation that crashes runs whose heartbeats stopped")
    w.add_argument("--within", type=float, default=90.0, help="seconds without a heartbeat (default 90)")
    c = sub.add_parser("clear", help="mark one flow run Crashed")
    c.add_argument("flow_run_id")
    args = parser.parse_args(argv)
    if args.command == "watch":
        if args.within <= 30:
            parser.error("--within must exceed the heartbeat interval, at least 30 s")
        print(f"automations {', '.join(watch(args.within))}: a flow run with no heartbeat for {args.within:.0f} s is "
              f"marked Crashed (Cancelled if it was cancelling); set {HEARTBEAT_ENV} on every worker")
        return 0
    try:
        UUID(args.flow_run_id)
    except ValueError:
        parser.error(f"flow_run_id: {args.flow_run_id!r} is not a flow run id (a UUID)")
    print(f"flow run {args.flow_run_id}: {clear(args.flow_run_id)} -> Crashed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
