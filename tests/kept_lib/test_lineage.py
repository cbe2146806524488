from kept_lib.engine.lineage import RunRecord, lineage_tree, resolve_target
from kept_lib.engine.store import ArtifactStore


def _art(store, stage, key, parents):
    fields = {"parents": parents, "config": {"s": stage}, "code_version": "c0de", "code_modules": [], "entry": "m:f"}
    store.compute(stage, key, lambda out, ckpt: ((out / "x").write_text(stage), {})[1], fields)


def test_diamond_is_printed_once_per_node_with_last_run_status(tmp_path):
    store = ArtifactStore(tmp_path)
    _art(store, "a", "ka", {})
    _art(store, "b", "kb", {"a": "ka"})
    _art(store, "c", "kc", {"a": "ka"})
    _art(store, "d", "kd", {"b": "kb", "c": "kc"})
    run = RunRecord(store=store)
    for stage, key, status in [("a", "ka", "reused"), ("b", "kb", "reused"), ("c", "kc", "computed"), ("d", "kd", "computed")]:
        run.add(stage, key, status, 0.1)
    run.finish()
    lines = lineage_tree(store, *resolve_target(store, "d")).splitlines()
    assert lines[0].startswith("d kd") and lines[0].endswith("computed")
    assert lines[1].startswith("├── b kb") and lines[1].endswith("reused")
    assert lines[2].startswith("│   └── a ka") and lines[2].endswith("reused")
    assert lines[3].startswith("└── c kc") and lines[3].endswith("computed")
    assert lines[4] == "    └── a ka  (shown above)"
    assert len(lines) == 5
    assert resolve_target(store, "b/k") == ("b", "kb")
