"""A killed training run, simulated: the checkpoint save raises once the checkpoint is on disk.

Production code has no stop hooks; a test that needs an interrupted run replaces the ``save_checkpoint``
name a training module uses (kept_lib.training.checkpoints') by one that writes the checkpoint and then raises.
"""

from __future__ import annotations


class SimulatedKill(RuntimeError):
    """Stands for a process killed right after it wrote a checkpoint."""


def kill_after_checkpoint(monkeypatch, module, step: int) -> None:
    """Make ``module.save_checkpoint`` raise :class:`SimulatedKill` right after it wrote the checkpoint of an
    optimizer step >= ``step`` (earlier checkpoints are written as usual)."""
    real = module.save_checkpoint

    def save_then_die(checkpoint_dir, at, **kwargs):
        path = real(checkpoint_dir, at, **kwargs)
        if at >= step:
            raise SimulatedKill(f"killed after the checkpoint of step {at}")
        return path

    monkeypatch.setattr(module, "save_checkpoint", save_then_die)
