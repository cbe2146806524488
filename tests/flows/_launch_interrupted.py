"""Test driver: an interrupted data-parallel run of ``flows/finetune_launch.py``, then its resumption.

    python -m torch.distributed.run --nproc_per_node 2 _launch_interrupted.py STEP [launch arguments ...]

First every rank runs ``launch.main(arguments)`` with a simulated kill: rank 0 writes each checkpoint and
every rank waits for it (``Accelerator.wait_for_everyone`` in ``train_lora``); once the checkpoint of an
optimizer step >= STEP is on disk, that barrier raises ``SimulatedKill`` on all ranks (an interrupted job;
the other stages are built by rank 0 as usual). Rank 0 then prints one line
``CHECKPOINTS <json list of the checkpoint folder>``. Then the same ranks run ``launch.main(arguments)``
unchanged, which resumes from that checkpoint; the exit status is that run's. The library has no stop
hook: only accelerate's barrier is wrapped, in this process.
"""

import json
import os
import sys
from pathlib import Path

from accelerate import Accelerator

from flows import finetune_launch as launch


class SimulatedKill(RuntimeError):
    """Stands for the job killed right after a checkpoint."""


def _checkpoint_steps() -> list[int]:
    root = os.environ.get("KEPT_ARTIFACTS")  # set by launch.main from --store
    if not root:
        return []
    return [int(p.parent.name.split("_")[1]) for p in Path(root, "_checkpoints").glob("*/*/step_*/state.json")]


if __name__ == "__main__":
    step, args = int(sys.argv[1]), sys.argv[2:]
    real_wait = Accelerator.wait_for_everyone

    def wait_then_die(self):
        real_wait(self)
        if any(s >= step for s in _checkpoint_steps()):
            raise SimulatedKill(f"killed after the checkpoint of step {step}")

    Accelerator.wait_for_everyone = wait_then_die
    try:
        launch.main(args)
        sys.exit("the run was not interrupted")
    except SimulatedKill:
        pass
    Accelerator.wait_for_everyone = real_wait
    if os.environ.get("RANK") == "0":
        root = os.environ["KEPT_ARTIFACTS"]
        ckpt = os.path.join(root, "_checkpoints")
        found = sorted(os.path.relpath(os.path.join(d, f), ckpt) for d, dirs, _ in os.walk(ckpt) for f in dirs
                       if f.startswith("step_"))
        print("CHECKPOINTS " + json.dumps(found), flush=True)
    sys.exit(launch.main(args))
