"""Named input protocols: which t0 quantities a planner may read, as the paper's Table 2 tells them apart.

Every planner input is computed from poses at or before t0 (docs/data.md, *Ego kinematics*), with one
published exception, the UniAD/VAD high-level ``command``, which is derived from the ground-truth position
3 s ahead (``clips.navigation``). A protocol names the two switches that published tables report:

========================  ==========  =======  =================================================================
protocol                  ego status  command  rows it matches
========================  ==========  =======  =================================================================
``paper_ego``             yes         yes      Table 2 rows marked ``*`` (KEPT*, UniAD*, VAD-Base*, ...)
``paper_no_ego``          no          yes      Table 2 rows without ``*`` (UniAD, VAD-Base, KEPT)
``ego_no_command``        yes         no       ego-status planners without navigation (e.g. AD-MLP style)
``no_command``            no          no       images and the past trajectory only: nothing reads t0+
========================  ==========  =======  =================================================================

*Ego status* is the t0 kinematic state: current speed, forward and leftward acceleration, yaw rate. Without
it a prompt still shows the past states (x, y, speed at t0-3.0 ... t0-0.5 s), as the paper's prompt does in
its rows without ``*``. The baselines are labelled with the protocol of what they read
(``kept_lib.evaluation.baselines.BASELINE_INPUTS``), so one table compares like with like.

This module imports only the standard library (config classes import it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

InputProtocolName = Literal["paper_ego", "paper_no_ego", "ego_no_command", "no_command"]


@dataclass(frozen=True)
class InputProtocol:
    """What a planner reads at t0 besides the camera frames and the past trajectory.

    Attributes:
        name: the protocol's name (``InputProtocolName``).
        ego_status: reads the t0 ego status (speed, accelerations, yaw rate); marked ``*`` in tables.
        command: reads the navigation command, which is derived from the GT endpoint (reads the future).
        description: one line for tables and reports.
    """

    name: str
    ego_status: bool
    command: bool
    description: str

    @property
    def marks(self) -> str:
        """The table suffix: ``*`` for ego status (paper Table 2), ``†`` for the GT-derived command."""
        return ("*" if self.ego_status else "") + ("†" if self.command else "")


INPUT_PROTOCOLS: dict[str, InputProtocol] = {
    p.name: p
    for p in (
        InputProtocol("paper_ego", True, True,
                      "ego status (t0 speed, accelerations, yaw rate) + GT-derived command; Table 2 rows with *"),
        InputProtocol("paper_no_ego", False, True,
                      "past states + GT-derived command, no t0 ego status; Table 2 rows without *"),
        InputProtocol("ego_no_command", True, False, "past states + t0 ego status, no navigation command"),
        InputProtocol("no_command", False, False, "frames and past states only; nothing reads after t0"),
    )
}
assert tuple(INPUT_PROTOCOLS) == get_args(InputProtocolName)

#: Legend printed under every results table.
MARKS_LEGEND = (
    "`*` = uses ego status (t0 speed, acceleration or yaw rate), as in the paper's Table 2; "
    "`†` = uses the UniAD/VAD navigation command, which is derived from the ground-truth position 3 s "
    "ahead (it reads the future)"
)


def get_input_protocol(name: str) -> InputProtocol:
    """The protocol called ``name``.

    Raises:
        ValueError: no such protocol (the message lists the known ones).
    """
    try:
        return INPUT_PROTOCOLS[name]
    except KeyError:
        raise ValueError(f"unknown input protocol {name!r}; known: {list(INPUT_PROTOCOLS)}") from None

