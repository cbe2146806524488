"""The numeric environment (issue 33 points 2-4): the reproducible mode overrides whatever the outer environment
says about kernels and threads, in a fresh process, before torch / numpy load; manifests record it; ``kept show``'s
lines say when it differs from the quoted run's."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from kept_lib.engine.numerics import (
    REPRODUCIBLE_ENV,
    numeric_environment,
    numerics_fingerprint,
    numerics_lines,
)

REPO = Path(__file__).parents[2]

# What a fresh process reports after apply_numerics: torch's kernel level and threads, its switches, the BLAS pools
# (numpy's OpenBLAS and scikit-learn's OpenMP) and numpy's enabled SIMD dispatch targets above its baseline.
_PROBE = """
import json, sys
from kept_lib.engine.numerics import apply_numerics
loaded = apply_numerics(sys.argv[1])
import numpy, sklearn.cluster, threadpoolctl, torch
from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
print(json.dumps({
    "loaded_before": loaded,
    "capability": torch.backends.cpu.get_cpu_capability(),
    "threads": torch.get_num_threads(),
    "deterministic": torch.are_deterministic_algorithms_enabled(),
    "cudnn": [torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic],
    "blas": sorted({(p["internal_api"], p.get("architecture"), p["num_threads"]) for p in threadpoolctl.threadpool_info()}),
    "numpy_simd": sorted(f for f in __cpu_dispatch__ if __cpu_features__.get(f)),
    "cublas": __import__("os").environ.get("CUBLAS_WORKSPACE_CONFIG"),
}))
"""


def _probe(mode: str, **outer: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in REPRODUCIBLE_ENV and k != "KEPT_NUMERICS"}
    env.update(outer)
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], env=env, cwd=REPO, capture_output=True, text=True,
                         timeout=300, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_reproducible_mode_overrides_the_outer_environment():
    native_avx2 = _probe("native", ATEN_CPU_CAPABILITY="avx2", OMP_NUM_THREADS="2")
    assert native_avx2["capability"] == "AVX2" and native_avx2["threads"] == 2  # native keeps what it is given
    assert not native_avx2["deterministic"] and native_avx2["cublas"] is None
    probes = [_probe("reproducible", ATEN_CPU_CAPABILITY="avx2", OMP_NUM_THREADS="2", OPENBLAS_CORETYPE="Haswell"),
              _probe("reproducible", OMP_NUM_THREADS="1", MKL_CBWR="AVX512", NPY_DISABLE_CPU_FEATURES=""),
              _probe("reproducible")]
    for p in probes:
        assert p["loaded_before"] == []  # the settings came before any numeric library
        assert p["capability"] == "DEFAULT" and p["threads"] == 1 and p["deterministic"]
        assert p["cudnn"] == [False, True] and p["cublas"] == ":4096:8"
        assert {threads for _, _, threads in p["blas"]} == {1}
        assert {arch for api, arch, _ in p["blas"] if api == "openblas"} == {"Nehalem"}
        assert p["numpy_simd"] == []
    assert probes[0] == probes[1] == probes[2]


def test_apply_numerics_refuses_an_unknown_mode():
    from kept_lib.engine.numerics import apply_numerics

    with pytest.raises(ValueError, match="run.numerics"):
        apply_numerics("fast")


def test_config_switch_is_validated():
    from kept_lib.engine.config_loading import ConfigError
    from kept_lib.pipeline import KEPT

    assert KEPT.load_config([], ["run.numerics=reproducible"]).run.numerics == "reproducible"
    assert KEPT.load_config([], []).run.numerics == "native"
    with pytest.raises(ConfigError, match="run.numerics"):
        KEPT.load_config([], ["run.numerics=fast"])


def test_environment_record_names_cpu_kernels_threads_and_versions():
    import torch  # a process that computes with torch has it loaded when its manifest is written

    env = numeric_environment()
    json.dumps(env)  # a manifest field
    assert env["mode"] in ("native", "reproducible")
    for field in ("torch", "numpy", "scikit-learn", "transformers", "hnswlib", "mkl", "onednn"):
        assert isinstance(env[field], str) and env[field][0].isdigit(), field

    assert env["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert env["torch_threads"] == torch.get_num_threads() and env["torch_interop_threads"] >= 1
    assert env["cpu_model"]
    assert env["cuda"] is None  # no GPU on this machine: recorded as absent, not guessed


def test_gpu_record_names_model_driver_and_switches(monkeypatch):
    # no GPU here: torch.cuda answers as one H100 would, and the record must carry each answer
    import torch

    import kept_lib.engine.numerics as numerics

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda i: "NVIDIA H100 80GB HBM3")
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda i: (9, 0))
    monkeypatch.setattr(torch.backends.cudnn, "version", lambda: 91002)
    monkeypatch.setattr(numerics, "_nvidia_driver", lambda: "550.54.15")
    monkeypatch.setenv("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    cuda = numerics._cuda_facts(torch)
    assert cuda == {"device": "NVIDIA H100 80GB HBM3", "capability": [9, 0], "device_count": 1, "driver": "550.54.15",
                    "cuda": torch.version.cuda, "cudnn": 91002, "cudnn_benchmark": torch.backends.cudnn.benchmark,
                    "cudnn_deterministic": torch.backends.cudnn.deterministic, "cublas_workspace_config": ":4096:8"}
    assert "GPU NVIDIA H100 80GB HBM3 (driver 550.54.15" in numerics.describe_numerics({"cuda": cuda})


def test_manifest_records_the_numeric_environment(tmp_path):
    from kept_lib.engine.store import ArtifactStore

    store = ArtifactStore(tmp_path)

    def build(out, _ckpt):
        (out / "a.txt").write_text("x")
        return {}

    view, _ = store.compute("toy", "k" * 32, build, {"parents": {}, "config": {}, "code_version": "c"})
    recorded = view.manifest["environment"]["numerics"]
    assert recorded["mode"] in ("native", "reproducible") and recorded["torch_cpu_capability"]
    assert numerics_fingerprint(recorded) == numerics_fingerprint(numeric_environment())


def test_show_lines_say_when_the_quoted_run_differs():
    ours = numeric_environment()
    quoted = {"run": {"evaluate": "evaluate/6179675c621d"}}
    assert numerics_lines(ours, None)[0].startswith("numerics   ")
    assert len(numerics_lines(ours, None)) == 1
    assert len(numerics_lines(ours, {**quoted, "numerics": ours})) == 1  # same environment: nothing to say
    other = {**ours, "torch_cpu_capability": "AVX2", "mode": "reproducible"}
    lines = numerics_lines(ours, {**quoted, "numerics": other})
    assert len(lines) == 2 and lines[1].startswith("NOTE       computed under another numeric environment")
    assert "evaluate/6179675c621d" in lines[1] and "AVX2 there" in lines[1] and "mode" in lines[1]
    # a cpu name alone, or another set of loaded BLAS pools, decides no float: no note
    same_kernels = {**ours, "cpu_model": "another CPU", "blas": []}
    assert len(numerics_lines(ours, {**quoted, "numerics": same_kernels})) == 1
    assert "records no numeric environment" in numerics_lines(ours, quoted)[1]
    assert numerics_lines(None, None)[0].startswith("numerics   not recorded")


def test_the_numeric_mode_is_part_of_every_key():
    """A key names one result: the reproducible mode computes other floats, so no stage shares a key with its
    native twin (a native store is never reused by a reproducible run), and native keys do not name the mode."""
    from kept_lib.engine.dag import plan
    from kept_lib.pipeline import KEPT

    default = plan(KEPT.graph, KEPT.load_config())
    native = plan(KEPT.graph, KEPT.load_config([], ["run.numerics=native"]))
    reproducible = plan(KEPT.graph, KEPT.load_config([], ["run.numerics=reproducible"]))
    assert [s.key for s in native.stages] == [s.key for s in default.stages]
    assert not {s.key for s in reproducible.stages} & {s.key for s in native.stages}
    assert [s.config for s in reproducible.stages] == [s.config for s in native.stages]  # same sections: the code version moves


def test_the_record_does_not_load_torch_for_a_process_that_never_used_it():
    # a stage without torch (dataset, split) has no float from its kernels; importing it to say so cost ~3 s
    import subprocess
    import sys

    code = ("import json, sys; from kept_lib.engine.numerics import numeric_environment; env = numeric_environment(); "
            "print(json.dumps({'torch_loaded': 'torch' in sys.modules, 'has_capability': 'torch_cpu_capability' in env, "
            "'torch_version': env['torch'], 'mode': env['mode']}))")
    out = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert out["torch_loaded"] is False and out["has_capability"] is False
    assert out["torch_version"] and out["mode"] == "native"  # the installed build is still named
