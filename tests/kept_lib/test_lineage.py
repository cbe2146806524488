from kept_lib.engine.lineage import RunRecord, lineage_tree, resolve_target
from kept_lib.engine.artifact_keys import artifact_key
from kept_lib.engine.store import ArtifactStore


def _art(store, stage, parents):
    """A real artifact: its key is the hash of what its manifest records (lineage flags any other as EDITED)."""
    fields = {"parents": parents, "config": {"s": stage}, "code_version": "c0de", "code_modules": [], "entry": "m:f"}
    key = artifact_key(stage, "c0de", fields["config"], parents)
    store.compute(stage, key, lambda out, ckpt: ((out / "x").write_text(stage), {})[1], fields)
    return key


def test_diamond_is_printed_once_per_node_with_last_run_status(tmp_path):
    store = ArtifactStore(tmp_path)
    ka = _art(store, "a", {})
    kb = _art(store, "b", {"a": ka})
    kc = _art(store, "c", {"a": ka})
    kd = _art(store, "d", {"b": kb, "c": kc})
    run = RunRecord(store=store)
    for stage, key, status in [("a", ka, "reused"), ("b", kb, "reused"), ("c", kc, "computed"), ("d", kd, "computed")]:
        run.add(stage, key, status, 0.1)
    run.finish()
    lines = lineage_tree(store, *resolve_target(store, "d")).splitlines()
    assert lines[0].startswith(f"d {kd[:12]}") and lines[0].endswith("computed")
    assert lines[1].startswith(f"├── b {kb[:12]}") and lines[1].endswith("reused")
    assert lines[2].startswith(f"│   └── a {ka[:12]}") and lines[2].endswith("reused")
    assert lines[3].startswith(f"└── c {kc[:12]}") and lines[3].endswith("computed")
    assert lines[4] == f"    └── a {ka[:12]}  (shown above)"
    assert len(lines) == 5
    assert resolve_target(store, f"b/{kb[:6]}") == ("b", kb)
