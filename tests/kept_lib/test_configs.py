"""The shipped YAML configs validate; the demo's values and the config layers are where kept_lib/config.py says."""

from pathlib import Path

import pytest
import yaml

from kept_lib.config import PipelineConfig
from kept_lib.engine.config_loading import ConfigError, load_config

REPO = Path(__file__).parents[2]


def test_the_demo_is_the_defaults_and_a_named_section_starts_from_its_class(tmp_path):
    """No --config runs the embedded demo: the class defaults, and DEMO_SECTIONS for the five sections whose classes
    hold the paper's recipe; an override then changes one field of it. A file that names such a section starts
    it from the class, field by field (docs/configs.md); no file in configs/ is a dump of the defaults to
    regenerate (`kept config` prints them)."""
    from kept_lib.config import DEMO_SECTIONS
    from kept_lib.finetune.config import StageAConfig
    from kept_lib.pipeline import KEPT

    demo = PipelineConfig()
    assert KEPT.default_config is None and KEPT.load_config() == demo
    for section, values in DEMO_SECTIONS.items():
        assert {k: getattr(getattr(demo, section), k) for k in values} == values
    assert (demo.stage_a.lr, demo.predict.number_choice, demo.pretrain.enabled) == (3e-3, "mean", True)
    overridden = KEPT.load_config(overrides=["stage_a.epochs=2", "predict.top_k=1"])
    assert overridden.stage_a == demo.stage_a.model_copy(update={"epochs": 2.0})
    assert (overridden.predict.number_choice, overridden.predict.top_k) == ("mean", 1)
    (tmp_path / "mine.yaml").write_text("stage_a: {epochs: 2}\n")
    named = KEPT.load_config([str(tmp_path / "mine.yaml")])
    assert named.stage_a == StageAConfig(epochs=2) and named.stage_b == demo.stage_b
    assert all(yaml.safe_load(p.read_text()) != demo.model_dump(mode="json") for p in (REPO / "configs").glob("*.yaml"))


def test_nuscenes_example_validates():
    cfg = load_config(PipelineConfig, [REPO / "configs" / "nuscenes.yaml"])
    assert cfg.dataset.source == "nuscenes" and cfg.encoder.epochs == 50 and cfg.stage_c.epochs == 10
    assert cfg.vlm.model.startswith("/models/")


def test_smoke_config_validates():
    load_config(PipelineConfig, [REPO / "tests" / "assets" / "smoke.yaml"])


@pytest.mark.parametrize("override, needle", [
    ("kb.n_clusters=0", r"kb\.n_clusters: .*greater than or equal to 1"),
    ("encoder.model.frames=0", r"encoder\.model\.frames: .*greater than or equal to 1"),
    ("encoder.val_fraction=1.0", r"encoder\.val_fraction: .*less than 1"),
    ("retrieve.top_k=9", r"retrieve\.top_k: .*less than or equal to 5"),
    ("encoder.max_val_clips=1", r"encoder\.max_val_clips: .*greater than or equal to 2"),
    # shared constrained types (kept_lib/engine/config_types.py); a subclass's own default keeps its bound
    ("stage_c.epochs=0", r"stage_c\.epochs: .*greater than 0"),
    ("stage_b.max_samples=-1", r"stage_b\.max_samples: .*greater than or equal to 0"),
    ("pretrain.max_samples=0", r"pretrain\.max_samples: .*greater than or equal to 1"),
    ("pretrain.change_probability=1.5", r"pretrain\.change_probability: .*less than or equal to 1"),
    ("kb.M=1", r"kb\.M: .*greater than or equal to 2"),
    ("kb.probe_margin=3", r"kb\.probe_margin: .*less than or equal to 2"),
    ("predict.top_k=6", r"predict\.top_k: .*less than or equal to 5"),
    ("encoder.negative_window=-1", r"encoder\.negative_window: .*greater than or equal to 0"),
])
def test_field_constraints_name_the_field_in_the_config_error(override, needle):
    """Bounds are pydantic Field constraints (ge / gt / le / lt); the error still names section.field."""
    with pytest.raises(ConfigError, match=needle):
        load_config(PipelineConfig, overrides=[override])
    assert load_config(PipelineConfig, overrides=["encoder.max_val_clips=null"]).encoder.max_val_clips is None


def test_rehearsal_config_is_the_paper_recipe():
    """configs/rehearsal.yaml (issue 19) shrinks sizes only: the paper's LoRA policy, K = 2, constrained decoding,
    and a generation budget that fits a contract answer in Qwen's digit-by-digit tokens (~190)."""
    from kept_lib.finetune.config import StageCConfig

    cfg = load_config(PipelineConfig, [REPO / "configs" / "rehearsal.yaml"])
    paper = StageCConfig()
    for stage in (cfg.stage_a, cfg.stage_b, cfg.stage_c):
        assert stage.trainable == paper.trainable and stage.target_modules == paper.target_modules
        assert (stage.lora_rank, stage.lora_alpha, stage.lr) == (8, 16.0, 1e-4) and stage.gradient_checkpointing
    assert cfg.stage_c.top_k == cfg.predict.top_k == 2 and cfg.predict.constrained
    nuscenes = load_config(PipelineConfig, [REPO / "configs" / "nuscenes.yaml"])
    assert cfg.predict.max_new_tokens >= 200 and nuscenes.predict.max_new_tokens >= 200


def test_stage_c_cannot_be_switched_off_but_stages_a_and_b_can():
    """predict runs Stage C's model: switching it off is a config error, not a failed run after the others."""
    with pytest.raises(ConfigError, match=r"stage_c\.enabled=false: Stage C trains the planner"):
        load_config(PipelineConfig, overrides=["stage_c.enabled=false"])
    cfg = load_config(PipelineConfig, overrides=["stage_a.enabled=false", "stage_b.enabled=false"])
    assert not cfg.stage_a.enabled and not cfg.stage_b.enabled and cfg.stage_c.enabled


def test_loader_workers_and_cache_bounds_are_run_settings_of_stages_that_read_them():
    cfg = load_config(PipelineConfig, [REPO / "configs" / "nuscenes.yaml"])
    assert cfg.run.loader_workers == {"encoder": 14, "stage_a": 2, "stage_b": 2, "stage_c": 2}  # docs/data-path.md
    assert (cfg.run.cache_mib.frames, cfg.run.cache_mib.features) == (5120, 12288)
    assert PipelineConfig().run.loader_workers == {}  # the demo: every batch made in the stage's own process
    with pytest.raises(ValueError, match="only .*encoder"):
        PipelineConfig(run={"loader_workers": {"predict": 1}})  # predict has no loader workers: refused, not ignored
    with pytest.raises(ValueError, match=">= 0"):
        PipelineConfig(run={"loader_workers": {"stage_c": -1}})


def test_scale_config_builds_every_data_step_at_full_size_and_caps_only_training():
    """configs/scale.yaml (issue 35, bench/scale.py): the paper's split weights and sample counts, every subset
    retrieved, predicted and evaluated in full, all three collision protocols; only training is capped."""
    from kept_lib.clips.config import SplitConfig
    from kept_lib.evaluation.config import EvaluateConfig
    from kept_lib.finetune.config import StageAConfig, StageBConfig, StageCConfig

    cfg = load_config(PipelineConfig, [REPO / "configs" / "scale.yaml"])
    assert (cfg.dataset.source, cfg.dataset.version) == ("nuscenes", "v1.0-synth")
    assert cfg.split.proportions == SplitConfig().proportions == {"encoder": 10000.0, "finetune": 10000.0,
                                                                   "kb": 10000.0, "val": 4000.0}
    assert cfg.clips.stride == 1 and cfg.retrieve.subsets == ["finetune", "val", "test"]
    assert cfg.kb.ablation_strategies == ["exact", "kmeans", "hnsw", "kmeans_hnsw"]
    assert (cfg.stage_a.max_samples, cfg.stage_b.max_samples, cfg.stage_c.max_samples) == (100_000, 10_000, 10_000)
    assert StageAConfig().max_samples == 100_000 and StageCConfig().max_samples == 10_000
    assert StageBConfig().max_samples >= cfg.stage_b.max_samples
    assert cfg.predict.subset == "test" and cfg.predict.limit is None
    assert cfg.evaluate.protocols == EvaluateConfig().protocols and len(cfg.evaluate.protocols) == 3
    for stage in (cfg.pretrain, cfg.stage_a, cfg.stage_b, cfg.stage_c):
        assert stage.enabled and 0 < stage.max_steps <= 40  # the one thing capped: optimizer steps
    assert cfg.encoder.epochs == 1 and cfg.encoder.max_train_clips == 512
