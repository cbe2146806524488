"""The evaluation report and table name what they are: key, config digest, dataset, backbone, decoding, demo banner."""

import json

import pytest

from _demo_artifacts import build_demo_artifacts
from kept_lib.evaluation.config import BaselinesConfig, EgoMLPConfig, EvaluateConfig
from kept_lib.evaluation.provenance import TINY_BANNER, evaluation_provenance, provenance_html
from kept_lib.evaluation.stage import run_baselines_stage, run_evaluate_stage
from kept_lib.engine.lineage import artifact_config_digest
from kept_lib.engine.stage_api import ArtifactView, StageContext

WORLD = {"dataset": {"source": "synthetic", "synthetic": {"version": "v1.0-synth", "n_scenes": 8, "seed": 3}}}


@pytest.fixture(scope="module")
def parents(tmp_path_factory):
    root = tmp_path_factory.mktemp("prov")
    views = build_demo_artifacts(root, n_test=4, n_finetune=12)
    out = root / "baselines" / "k"
    out.mkdir(parents=True)
    s = run_baselines_stage(StageContext("baselines", BaselinesConfig(mlp=EgoMLPConfig(epochs=2, hidden_dim=8)),
                                         {"clips": views["clips"], "retrieve": views["retrieve"]}, out, show_progress=False))
    views["baselines"] = ArtifactView("baselines", "k", out, {"summary": s})
    return views


def _with_config(view: ArtifactView, config: dict) -> ArtifactView:
    return ArtifactView(view.stage, view.key, view.path, {**view.manifest, "key": view.key, "config": {**view.config, **config}})


def test_report_and_table_carry_the_provenance(tmp_path, parents):
    views = dict(parents)
    views["predict"] = _with_config(views["predict"], {"vlm": {"model": "tiny"},
                                                        "predict": {"constrained": True, "number_choice": "mean"}})
    views["dataset"] = _with_config(views["dataset"], WORLD)
    cfg = EvaluateConfig(n_report_clips=1)
    out = tmp_path / "evaluate"
    out.mkdir()
    run_evaluate_stage(StageContext("evaluate", cfg, views, out, show_progress=False, key="ab12" * 8,
                                    sections={"evaluate": cfg}))
    prov = json.loads((out / "provenance.json").read_text())
    html, table = (out / "report.html").read_text(), (out / "table.md").read_text()
    # the digest lineage prints for the stored artifact (its manifest's config is the planned sections)
    assert prov["config_digest"] == artifact_config_digest({"config": {"evaluate": cfg.model_dump(mode="json")}})
    for text in (html, table):
        assert "evaluate/" + "ab12" * 8 in text and prov["config_digest"] in text
        assert "synthetic nuScenes-format world v1.0-synth (8 scenes, seed 3)" in text
        assert "greedy, JSON grammar on, each number the token nearest the mean" in text and "(number_choice mean, ours" in text
    assert prov["demo_backbone"] and "class='banner'" in html and TINY_BANNER[:40] in table
    assert html.index("class='banner'") < html.index("<h2>")  # on top, before any figure


def test_a_named_checkpoint_has_no_demo_banner():
    p = evaluation_provenance("k", {}, {"predict": {"key": "pk", "config": {"vlm": {"model": "/m/Qwen2-VL-2B-Instruct"}}}})
    html = provenance_html(p)
    assert not p["demo_backbone"] and "banner" not in html and "Qwen2-VL-2B-Instruct (local checkpoint" in html
    assert "predict/pk" in html


def test_nuscenes_and_unknown_parents_are_named_as_such():
    p = evaluation_provenance("k", {}, {"dataset": {"config": {"dataset": {"source": "nuscenes", "version": "v1.0-mini",
                                                                           "dataroot": "/data/nuscenes"}}}})
    assert p["dataset"]["text"] == "nuScenes v1.0-mini at /data/nuscenes"
    assert p["backbone"]["kind"] == "unknown" and p["banner"] is None  # no predict manifest: never claimed tiny


@pytest.mark.parametrize("predict, text", [
    ({"constrained": True, "number_choice": "token"}, "greedy, JSON grammar on, each number the model's most likely token "
                                                      "(number_choice token, the paper's decoding)"),
    ({"constrained": False, "do_sample": True}, "sampling, JSON grammar off, each number the model's most likely token"),
    ({"constrained": True, "number_choice": "median"}, "median of the model's distribution over whole-number tokens "
                                                       "(number_choice median, ours"),
])
def test_the_decoding_is_named_from_the_predict_config(predict, text):
    """A predict config from before ``number_choice`` existed decoded with generate(): it reads as ``token``."""
    p = evaluation_provenance("k", {}, {"predict": {"key": "pk", "config": {"vlm": {"model": "tiny"}, "predict": predict}}})
    assert text in p["decoding"]["text"]
    assert evaluation_provenance("k", {}, {})["decoding"]["kind"] == "unknown"


def _run_facts(overrides: list[str]):
    """The run facts the engine gives a stage computing under the default pipeline config plus ``overrides``."""
    from kept_lib.engine.run_history import run_config_facts
    from kept_lib.pipeline import KEPT

    return run_config_facts(KEPT.load_config([], overrides), "c0de" * 4)


def test_two_runs_reports_differ_in_their_run_config_digest_overrides_and_code(tmp_path, parents):
    """Issue 37.1: the report of predict.top_k=1 named only the evaluate section's digest, the default's too."""
    texts = {}
    for name, overrides in (("default", []), ("top_k", ["predict.top_k=1", "store.root=/elsewhere"])):
        cfg = EvaluateConfig(n_report_clips=1)
        out = tmp_path / name
        out.mkdir()
        run = _run_facts(overrides)
        run_evaluate_stage(StageContext("evaluate", cfg, dict(parents), out, show_progress=False, key="cd34" * 8,
                                        sections={"evaluate": cfg}, run=run))
        texts[name] = ((out / "report.html").read_text(), (out / "table.md").read_text(), run)
    for html, table, run in texts.values():
        for text in (html, table):
            assert run["config_digest"] in text and "c0dec0dec0dec0de" in text
            # issue 33.1: a content file names no host and no date (they are the manifest's), so a recompute of
            # the key, here or on another machine, writes the same bytes
            assert run["machine"]["platform"] not in text and " UTC" not in text and "kept show evaluate" in text
    assert texts["default"][2]["config_digest"] != texts["top_k"][2]["config_digest"]
    assert "predict.top_k=1" in texts["top_k"][0] and "predict.top_k=1" not in texts["default"][0]
    assert "store.root" not in texts["top_k"][1]  # where the store is changes no result


def test_run_differences_from_the_defaults_are_the_overrides_given():
    # the default run is PipelineConfig's defaults (no config file), so it differs in nothing;
    # measured against that run, not assumed, so the property holds on any checkout
    base = set(_run_facts([])["differences_from_defaults"])
    facts = _run_facts(["predict.top_k=1", "kb.n_clusters=7", "encoder.epochs=2"])
    assert set(facts["differences_from_defaults"]) - base == {"encoder.epochs=2", "kb.n_clusters=7", "predict.top_k=1"}
    assert set(_run_facts(["predict.top_k=2"])["differences_from_defaults"]) == base  # the default value


def test_a_grafted_backbone_is_named_as_a_graft_not_a_local_checkpoint():
    from kept_lib.evaluation.provenance import _backbone

    graft = _backbone({"config": {"vlm": {"model": "smollm2-135m"}}})
    assert graft["kind"] == "graft" and "SmolLM2-135M-Instruct" in graft["text"] and "local checkpoint" not in graft["text"]
    assert _backbone({"config": {"vlm": {"model": "/m/any.gguf"}}})["kind"] == "graft"
    assert _backbone({"config": {"vlm": {"model": "/models/Qwen2-VL-2B"}}})["kind"] == "checkpoint"
