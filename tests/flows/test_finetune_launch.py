"""Data-parallel fine-tuning: two real CPU ranks (torchrun, gloo) train what one process trains.

The slow tests run ``flows/finetune_launch.py`` under ``python -m torch.distributed.run --nproc_per_node 2``
on the smoke world (tests/assets/smoke.yaml, Stage B on 11 clips, 1.5 epochs, batch 1 x grad_accum 4, LoRA
dropout on): interrupted after step 1, resumed, then compared with a single-process run of the *same*
config -- the same key, so the single process first reuses the 2-rank artifact, then is forced to rebuild
it. A world size that does not divide ``grad_accum`` is refused before anything is built. The plan itself
(W-rank steps = single-process steps) is tested in tests/kept_lib/finetune/test_batch_plan.py.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from _smoke import free_port

from kept_lib import KEPT_PIPELINE
from kept_lib.finetune.config import StageBConfig
from kept_lib.finetune.batch_plan import micro_batch_plan

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
SMOKE = REPO / "tests" / "assets" / "smoke.yaml"
N_TRAIN = 11  # odd, and 1.5 epochs: 11 + round(5.5) = 17 micro-batches of 1 clip, 4 per step -> 5 steps
ACCUM = 4  # 2 per rank on 2 ranks; step 3 spans the epoch end (micro-batches 8..11 = epoch 0: 8-10, epoch 1: 0)


# ------------------------------------------------------------------------------------------ the plan


def test_the_smoke_run_below_spans_an_epoch_end_and_pads_rank_1():
    """What the two-rank test asserts, derived from the plan: the resumed steps 2-5 and their shards."""
    cfg = StageBConfig(epochs=1.5, per_device_batch_size=1, grad_accum=ACCUM, seed=0)
    single = micro_batch_plan(N_TRAIN, cfg)
    assert len(single) == 17 and [e for e, _ in single[8:12]] == [0, 0, 0, 1]
    plans = [micro_batch_plan(N_TRAIN, cfg, r, 2) for r in range(2)]
    resumed = [p[1 * ACCUM // 2:] for p in plans]  # after step 1
    assert [sum(len(b) for _, b in p) for p in resumed] == [7, 6]  # rank 1: 6 clips and 2 padding micro-batches
    assert [sum(1 for _, b in p if not b) for p in resumed] == [1, 2]
    epoch_samples = [len({i for p in resumed for e, b in p if e == ep for i in b}) for ep in (0, 1)]
    assert epoch_samples == [7, 6]


def test_only_the_fine_tuning_stages_are_data_parallel():
    from kept_lib.engine.config_loading import load_config
    from flows.finetune_launch import is_data_parallel
    from kept_lib.engine.dag import load_definition, plan

    d = load_definition(KEPT_PIPELINE)
    the_plan = plan(d.graph, load_config(d.config_model, [SMOKE]))
    assert [s.name for s in the_plan.stages if is_data_parallel(s)] == ["pretrain", "stage_a", "stage_b", "stage_c"]


def test_kept_run_refuses_to_start_under_a_launcher(monkeypatch, capsys):
    from flows.cli import main

    monkeypatch.setenv("WORLD_SIZE", "2")
    assert main(["run", "--stage", "stage_b"]) == 2
    assert "flows.finetune_launch" in capsys.readouterr().err


def test_rank_stores_compose_the_base_store_and_keep_its_compute_contract(tmp_path):
    """Rank 0 announces only a build that happens (under the key's lock); another rank trains in an empty
    scratch folder, waits for rank 0's commit and gets the committed artifact back. Neither is a subclass."""
    from flows.finetune_launch import _AnnouncingStore, _JoiningStore
    from kept_lib.engine.store import ArtifactStore

    store = ArtifactStore(tmp_path / "store")
    told = []
    leader = _AnnouncingStore(store, lambda: told.append("build"))
    assert not isinstance(leader, ArtifactStore) and leader.root == store.root  # reads are the store's

    def build(out_dir, checkpoint_dir):
        (out_dir / "a.txt").write_text("x")
        return {"n": 1}

    view, status = leader.compute("stage_b", "k1", build, {"parents": {}})
    assert (status, told, leader.announced) == ("computed", ["build"], True) and view.summary == {"n": 1}
    again = _AnnouncingStore(store, lambda: told.append("again"))
    assert again.compute("stage_b", "k1", build, {})[1] == "reused" and not again.announced and told == ["build"]

    seen = []
    follower = _JoiningStore(store, 1, lambda: store.compute("stage_b", "k2", build, {}))  # rank 0 commits
    view, status = follower.compute("stage_b", "k2", lambda out, ck: seen.append((out, ck)) or {}, {})
    assert status == "joined" and view.summary == {"n": 1} and seen[0][1] == store.checkpoint_dir("stage_b", "k2")
    with pytest.raises(RuntimeError, match="only rank 0 may write"):
        _JoiningStore(store, 1, lambda: None).compute("stage_b", "k3", build, {})


def _smoke(overrides=()):
    from kept_lib.engine.config_loading import load_config
    from kept_lib.engine.dag import load_definition, plan

    d = load_definition(KEPT_PIPELINE)
    cfg = load_config(d.config_model, [SMOKE], list(overrides))
    return cfg, plan(d.graph, cfg, until="stage_c")


def test_launch_names_every_fine_tuning_stage_whose_grad_accum_the_world_cannot_share():
    from flows.finetune_launch import world_size_problems

    cfg, the_plan = _smoke(["pretrain.grad_accum=4", "stage_a.grad_accum=4", "stage_b.grad_accum=2", "stage_c.grad_accum=8"])
    assert world_size_problems(the_plan, cfg, 1) == {} and world_size_problems(the_plan, cfg, 2) == {}
    four = world_size_problems(the_plan, cfg, 4)
    assert list(four) == ["stage_b"]
    assert four["stage_b"].startswith("stage_b.grad_accum=2 cannot be split over 4 data-parallel ranks")
    assert "use 2 ranks (or one process)" in four["stage_b"] and "a multiple of 4" in four["stage_b"]
    three = world_size_problems(the_plan, cfg, 3)
    assert list(three) == ["pretrain", "stage_a", "stage_b", "stage_c"]
    assert three["stage_c"].startswith("stage_c.grad_accum=8 cannot be split over 3")
    assert "use 2, 4 or 8 ranks" in three["stage_c"]


class _Store:
    """Stands in for the artifact store: which stages are whole (``check`` is None for those)."""

    def __init__(self, whole=(), readable=True):
        self.whole, self.readable, self.asked = set(whole), readable, []

    def check(self, stage, key):
        assert self.readable, "only rank 0 may look at the store"
        self.asked.append(stage)
        return None if stage in self.whole else "missing"


def test_launch_refuses_the_world_before_any_stage_unless_the_stage_is_stored():
    from flows.finetune_launch import LaunchError, _check_world_size

    cfg, the_plan = _smoke(["stage_a.grad_accum=3", "stage_b.grad_accum=2", "stage_c.grad_accum=4"])
    rank0 = SimpleNamespace(rank=0, world=2, broadcast_int=lambda v: v)
    with pytest.raises(LaunchError, match=r"^stage_a\.grad_accum=3 cannot be split over 2 .* use 3 ranks"):
        _check_world_size(rank0, the_plan, cfg, _Store(), force=())
    _check_world_size(rank0, the_plan, cfg, _Store(whole={"stage_a"}), force=())  # stored: reused, not trained
    with pytest.raises(LaunchError, match=r"^stage_a\.grad_accum=3"):
        _check_world_size(rank0, the_plan, cfg, _Store(whole={"stage_a"}), force=["stage_a"])
    # another rank does not read the store: it takes rank 0's answer (the index of the stage to refuse)
    rank1 = SimpleNamespace(rank=1, world=2, broadcast_int=lambda v: 0)
    with pytest.raises(LaunchError, match=r"^stage_a\.grad_accum=3"):
        _check_world_size(rank1, the_plan, cfg, _Store(readable=False), force=())
    told_ok = SimpleNamespace(rank=1, world=2, broadcast_int=lambda v: -1)
    _check_world_size(told_ok, the_plan, cfg, _Store(readable=False), force=())
    # a world that divides every grad_accum needs no collective at all
    no_collective = SimpleNamespace(rank=0, world=2, broadcast_int=None)  # calling it would raise TypeError
    fine_cfg, fine_plan = _smoke(["stage_a.grad_accum=4", "stage_b.grad_accum=2", "stage_c.grad_accum=2"])
    _check_world_size(no_collective, fine_plan, fine_cfg, _Store(readable=False), force=())


# ------------------------------------------------------------------------------------------ two ranks

OVERRIDES = [  # config X: the same for the two ranks and the one process
    "pretrain.enabled=false", "stage_a.enabled=false",  # stage_b starts from the backbone: no model upstream to build
    f"stage_b.max_samples={N_TRAIN}", "stage_b.epochs=1.5", "stage_b.per_device_batch_size=1", "stage_b.lr=0.01",
    f"stage_b.grad_accum={ACCUM}", "stage_b.checkpoint_every_steps=1", "stage_b.val_limit=3",
    "stage_b.warmup_ratio=0.2",  # ceil(0.2 x 5) = 1 warm-up step
    "stage_b.lora_dropout=0.1",  # dropout masks must follow the micro-batch, not the rank
    "stage_b.trainable={language_model: lora, lm_head: full}", "vlm.device=cpu",
]


def _torchrun(args: list[str], store: Path, extra: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    """Two CPU ranks (gloo); a deadlock fails on the collectives' timeout or, at worst, subprocess's."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MASTER_ADDR": "127.0.0.1", "HF_HUB_OFFLINE": "1",
           "TRANSFORMERS_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false", "CUDA_VISIBLE_DEVICES": ""}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(free_port()), *args, "--stage", "stage_b", "--store", str(store),
           "--timeout-min", "2", "--wait-timeout-min", "4", "-c", str(SMOKE), *OVERRIDES, *extra]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=400)


def _planned(store: Path, extra: tuple[str, ...] = ()):
    from kept_lib.engine.config_loading import load_config
    from kept_lib.engine.dag import load_definition, plan

    d = load_definition(KEPT_PIPELINE)
    cfg = load_config(d.config_model, [SMOKE], [*OVERRIDES, *extra, f"store.root={store}"])
    return cfg, plan(d.graph, cfg, until="stage_b")


def _tensors(path: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(path))


WEIGHTS = ("adapter/adapter_model.safetensors", "model/model.safetensors")


@pytest.mark.slow
def test_two_cpu_ranks_train_the_artifact_one_process_trains_from_the_same_config(tmp_path):
    from flows.finetune_launch import run_stages
    from kept_lib.engine.lineage import RUNS_DIR, latest_run
    from kept_lib.engine.store import ArtifactStore
    from kept_lib.vlm.backbone import load_vlm

    store_root = tmp_path / "store"
    store = ArtifactStore(store_root)
    _, the_plan = _planned(store_root)
    key = the_plan.get("stage_b").key
    upstream = [s for s in the_plan.stages if s.name != "stage_b"]

    # 1. two ranks: interrupted after optimizer step 1 of 5 (rank 0 alone built every upstream stage), then
    # resumed by the same two ranks from rank 0's checkpoint (_launch_interrupted.py)
    proc = _torchrun([str(HERE / "_launch_interrupted.py"), "1"], store_root)
    assert proc.returncode == 0, proc.stderr[-4000:]
    ckpts = [json.loads(line.split(" ", 1)[1]) for line in proc.stdout.splitlines() if line.startswith("CHECKPOINTS ")]
    assert ckpts == [[f"stage_b/{key}/step_00000001"]]  # one checkpoint, written once (by rank 0)
    runs = [json.loads(p.read_text()) for p in sorted((store_root / RUNS_DIR).glob("2*.json"))]
    assert [r["status"] for r in runs] == ["failed", "completed"] and all("2 ranks" in r["command"] for r in runs)
    assert [(s["stage"], s["status"]) for s in runs[0]["stages"]] == [(s.name, "computed") for s in upstream]
    assert [(s["stage"], s["status"]) for s in runs[1]["stages"]] == (
        [(s.name, "reused") for s in upstream] + [("stage_b", "computed")])
    assert runs[1] == latest_run(store)
    for s in the_plan.stages:  # one whole artifact per stage, nothing half-written, checkpoints cleaned up
        assert [p.name for p in (store_root / s.name).iterdir() if not p.name.startswith(".")] == [s.key]
        assert store.check(s.name, s.key, deep=True) is None
    assert not store.checkpoint_dir("stage_b", key).exists()
    assert not any((store_root / "stage_b" / ".tmp").iterdir())

    art = store_root / "stage_b" / key
    dp = store.view("stage_b", key).summary
    assert dp["world_size"] == 2 and dp["grad_accum_per_rank"] == ACCUM // 2 and dp["effective_batch_size"] == ACCUM
    assert dp["resumed_from_step"] == 1 and dp["steps_done"] == dp["total_steps"] == 5
    # the resumed call trained steps 2-5 = single-process micro-batches 4..16 (rank 0 the even ones, rank 1 the
    # odd ones and two padding micro-batches in step 5): epoch 0 clips 4-10, epoch 1 clips 0-5; no clip twice
    assert dp["n_train"] == N_TRAIN and dp["rank_samples"] == [7, 6]
    assert dp["epoch_samples"] == [7, 6] and dp["sample_visits_max"] == 1
    assert dp["rank_start_weight_max_abs_diff"] == 0.0  # both ranks resumed from the same weights ...
    assert dp["rank_weight_max_abs_diff"] == 0.0  # ... and ended with the same weights
    assert dp["final_val_loss"] < dp["first_val_loss"]  # it learned
    lora_b = [t for n, t in _tensors(art / WEIGHTS[0]).items() if "lora_B" in n]
    assert lora_b and max(float(t.abs().max()) for t in lora_b) > 1e-3  # LoRA B starts at 0: it trained
    model, _ = load_vlm(art / "model", device="cpu")  # rank 0's merged model loads like the backbone
    embed = _tensors(art / "model/model.safetensors")["model.embed_tokens.weight"]  # trained (tied to lm_head)
    assert torch.equal(model.model.language_model.embed_tokens.weight.detach(), embed)
    dp_weights = {f: _tensors(art / f) for f in WEIGHTS}  # in memory: the single process replaces the folder
    dp_curves = _curves(art)

    # 2. one process, the same config X (the world-1 launch path): the same key, so it reuses the 2-rank
    # artifact -- then, forced, trains it again, and must reproduce it
    args = (KEPT_PIPELINE, "stage_b", [str(SMOKE)], [*OVERRIDES, f"store.root={store_root}"])
    statuses = run_stages(*args)
    assert statuses["stage_b"] == (key, "reused") and statuses["clips"][1] == "reused"
    statuses = run_stages(*args, force=["stage_b"])
    assert statuses["stage_b"] == (key, "forced")
    one = store.view("stage_b", key).summary
    assert one["world_size"] == 1 and one["grad_accum_per_rank"] == ACCUM and one["effective_batch_size"] == ACCUM
    assert one["rank_samples"] == [17] and one["epoch_samples"] == [N_TRAIN, 6]
    assert one["total_steps"] == 5 and one["resumed_from_step"] == 0

    for f in WEIGHTS:
        ta, tb = dp_weights[f], _tensors(art / f)
        assert ta.keys() == tb.keys()
        for name in ta:
            torch.testing.assert_close(ta[name], tb[name], atol=2e-5, rtol=1e-4, msg=f"{f}:{name}")
    cb = _curves(art)
    assert dp_curves["step"] == cb["step"] == [0, 1, 2, 3, 4, 5]
    assert dp_curves["epoch"] == cb["epoch"]
    assert dp_curves["lr"] == pytest.approx(cb["lr"], rel=1e-12)  # the same schedule: 5 steps, 1 of warm-up
    assert cb["lr"][1] == pytest.approx(0.01) and cb["lr"][-1] == pytest.approx(0.0, abs=1e-12)  # lr after each step
    assert dp_curves["train_loss"][1:] == pytest.approx(cb["train_loss"][1:], rel=1e-5)
    for i in (0, -1):
        assert dp_curves["val_loss"][i] == pytest.approx(cb["val_loss"][i], rel=1e-5)


@pytest.mark.slow
def test_two_ranks_refuse_a_grad_accum_they_cannot_share_before_building_anything(tmp_path):
    store_root = tmp_path / "store"
    proc = _torchrun(["-m", "flows.finetune_launch"], store_root, extra=("stage_b.grad_accum=3",))
    assert proc.returncode != 0
    for rank in (0, 1):
        assert (f"kept launch [rank {rank}]: stage_b.grad_accum=3 cannot be split over 2 data-parallel ranks"
                in proc.stderr), proc.stderr[-4000:]
    assert "use 3 ranks (or one process), or set stage_b.grad_accum to a multiple of 2" in proc.stderr
    _, the_plan = _planned(store_root, ("stage_b.grad_accum=3",))
    assert [s.name for s in the_plan.stages if (store_root / s.name).exists()] == []  # nothing built upstream


def _curves(artifact: Path) -> dict[str, list[float]]:
    import pandas as pd

    df = pd.read_parquet(artifact / "curves.parquet")
    return {c: [None if v != v else float(v) for v in df[c]] for c in ("step", "epoch", "lr", "train_loss", "val_loss")}
