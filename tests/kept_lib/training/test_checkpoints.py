"""The one checkpoint format both training loops share (kept_lib.training.checkpoints)."""

from __future__ import annotations

import logging
import math

import pytest
import torch

from kept_lib.training.checkpoints import (
    STATE_FILE,
    checkpoint_path,
    list_checkpoints,
    newest_checkpoint,
    read_checkpoint,
    save_checkpoint,
)
from kept_lib.training.lr_schedule import lr_scheduler


def _run(seed=0):
    torch.manual_seed(seed)
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    sched = lr_scheduler(opt, "cosine", 1, 10)
    for _ in range(3):
        model(torch.randn(4, 3)).sum().backward()
        opt.step()
        sched.step()
        opt.zero_grad()
    return model, opt, sched


def test_checkpoint_round_trip_restores_optimizer_scheduler_and_rng(tmp_path):
    model, opt, sched = _run()
    path = save_checkpoint(tmp_path, 3, tensors={"model": model.state_dict()}, optimizer=opt, scheduler=sched,
                           state={"fingerprint": {"n": 1}, "curves": [{"loss": math.nan}]})
    assert path == checkpoint_path(tmp_path, 3) and path.name == "step_00000003"
    assert {p.name for p in path.iterdir()} == {"model.safetensors", "optimizer.safetensors", "rng.safetensors",
                                                STATE_FILE}
    expected_draw = torch.rand(3)  # the RNG state was saved before this draw
    ck = read_checkpoint(path, required=("curves",))
    assert ck.step == 3 and math.isnan(ck.state["curves"][0]["loss"])
    fresh_model, fresh_opt, fresh_sched = _run(seed=1)
    fresh_model.load_state_dict(ck.tensors["model"])
    ck.restore(fresh_opt, fresh_sched)
    assert torch.equal(torch.rand(3), expected_draw)
    assert fresh_sched.last_epoch == sched.last_epoch and fresh_opt.param_groups[0]["lr"] == opt.param_groups[0]["lr"]
    for a, b in zip(fresh_opt.state_dict()["state"].values(), opt.state_dict()["state"].values()):
        assert all(torch.equal(a[k], b[k]) for k in ("exp_avg", "exp_avg_sq"))
    with pytest.raises(ValueError, match="lacks"):
        read_checkpoint(path, required=("epoch",))


def test_pruning_incomplete_folders_and_fingerprints(tmp_path, caplog):
    model, opt, sched = _run()
    log = logging.getLogger("test_training")
    for step in (1, 2, 3):
        save_checkpoint(tmp_path, step, tensors={"model": model.state_dict()}, optimizer=opt, scheduler=sched,
                        state={"fingerprint": "a"}, keep=2)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step_00000002", "step_00000003"]
    assert newest_checkpoint(tmp_path, "a", log).step == 3
    with caplog.at_level(logging.WARNING, logger="test_training"):
        assert newest_checkpoint(tmp_path, "b", log) is None
    assert "another config" in caplog.text
    (checkpoint_path(tmp_path, 3) / "optimizer.safetensors").write_bytes(b"broken")
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="test_training"):
        assert newest_checkpoint(tmp_path, "a", log) is None
    assert "unreadable" in caplog.text
    (checkpoint_path(tmp_path, 3) / STATE_FILE).unlink()  # a folder without state.json is no checkpoint
    assert newest_checkpoint(tmp_path, "a", log).step == 2
    assert newest_checkpoint(tmp_path / "missing", "a", log) is None
    with pytest.raises(ValueError, match="keep"):
        save_checkpoint(tmp_path, 4, tensors={}, optimizer=opt, scheduler=None, state={}, keep=0)


def test_save_safetensors_bytes_depend_only_on_content(tmp_path):
    # safetensors' own writer orders the metadata by a per-map random hash (about 15 distinct files in 20
    # saves of 4 entries); ours must write one file whatever the insertion order, and read back as saved
    from safetensors import safe_open

    from kept_lib.training.checkpoints import save_safetensors

    gen = torch.Generator().manual_seed(0)
    tensors = {"w": torch.randn(3, 5, generator=gen), "b": torch.randn(5, generator=gen),
               "ids": torch.arange(7, dtype=torch.int64)}
    entries = [("format", "kept-tfsf"), ("version", "1"), ("config", '{"a": "é"}'), ("in_dim", "23")]
    blobs = set()
    for i in range(12):
        order = entries[i % 4:] + entries[: i % 4]
        save_safetensors(tensors, tmp_path / f"{i}.safetensors", metadata=dict(order if i % 2 else order[::-1]))
        blobs.add((tmp_path / f"{i}.safetensors").read_bytes())
    assert len(blobs) == 1
    with safe_open(str(tmp_path / "0.safetensors"), "pt") as f:
        assert f.metadata() == dict(entries)
        assert set(f.keys()) == set(tensors)
        for k, v in tensors.items():
            assert torch.equal(f.get_tensor(k), v)
