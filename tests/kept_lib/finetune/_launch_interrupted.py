"""Test driver: an interrupted data-parallel run of ``kept_lib.finetune.launch``, then its resumption.

    python -m torch.distributed.run --nproc_per_node 2 _launch_interrupted.py STEP [launch arguments ...]

First every rank runs ``launch.main(arguments)`` with the stage functions' ``stop_after_step=STEP`` test
hook, so all ranks raise ``StopTraining`` right after optimizer step STEP and its checkpoint (an interrupted
job; the other stages are built by rank 0 as usual). Rank 0 then prints one line
``CHECKPOINTS <json list of the checkpoint folder>``. Then the same ranks run ``launch.main(arguments)``
unchanged, which resumes from that checkpoint; the exit status is that run's. The stage code is unchanged
(keys hash the source files): only the module attributes that ``load_entry`` looks up are wrapped.
"""

import functools
import json
import os
import sys

import kept_lib.finetune.stages as stages
from kept_lib.finetune import launch
from kept_lib.finetune.train import StopTraining

NAMES = ("run_stage_a", "run_stage_b", "run_stage_c")

if __name__ == "__main__":
    step, args = int(sys.argv[1]), sys.argv[2:]
    original = {n: getattr(stages, n) for n in NAMES}
    for n in NAMES:
        setattr(stages, n, functools.partial(original[n], stop_after_step=step))
    try:
        launch.main(args)
        sys.exit("the run was not interrupted")
    except StopTraining:
        pass
    for n in NAMES:
        setattr(stages, n, original[n])
    if os.environ.get("RANK") == "0":
        root = os.environ["KEPT_ARTIFACTS"]  # set by launch.main from --store
        ckpt = os.path.join(root, "_checkpoints")
        found = sorted(os.path.relpath(os.path.join(d, f), ckpt) for d, dirs, _ in os.walk(ckpt) for f in dirs
                       if f.startswith("step_"))
        print("CHECKPOINTS " + json.dumps(found), flush=True)
    sys.exit(launch.main(args))
