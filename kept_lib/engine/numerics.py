"""The numeric environment a stage computes under: recorded in every manifest, pinned by the reproducible mode.

A float result depends on more than its inputs: which kernels torch, MKL, oneDNN, OpenBLAS and numpy pick
for this CPU (AVX-512, AVX2, SSE: another summation order, fused multiply-adds or not), how many threads
split a reduction, and on CUDA which algorithms cuBLAS / cuDNN choose. ``run.numerics`` selects:

* ``native``: every library picks what is fastest on this machine. One machine repeats its own numbers
  (docs/reproducibility.md); another CPU may give other ones.
* ``reproducible``: the settings below, made before torch, numpy or scikit-learn load, so that every x86-64
  CPU runs the same baseline kernels on one thread. They are environment variables, so every process this
  one starts inherits them (the Prefect server, Dask workers, pool workers, torchrun ranks); the torch-level
  switches (deterministic algorithms, cuDNN) are applied by ``configure_torch`` in each process that runs
  a stage (``torch_threads`` and the finetune launcher call it).

``numeric_environment()`` is what a manifest records (``environment["numerics"]``).
"""

from __future__ import annotations

import os
import sys
from typing import Any, Literal

NumericsMode = Literal["native", "reproducible"]
MODE_ENV = "KEPT_NUMERICS"  # the mode, for the processes this one starts
#: intra-op threads of torch and BLAS threads of numpy / scipy / scikit-learn in the reproducible mode: a
#: reduction split over N threads adds in another order for each N, and 1 is the count every machine has
REPRODUCIBLE_THREADS = 1
#: numpy's runtime SIMD dispatch targets above its x86-64 baseline (SSE3), all switched off (unknown names
#: are ignored, so a numpy with fewer targets accepts the list)
_NUMPY_DISPATCH = ("SSSE3 SSE41 POPCNT SSE42 AVX F16C FMA3 AVX2 AVX512F AVX512CD AVX512_KNL AVX512_KNM "
                   "AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR")
#: what the reproducible mode puts in the environment (each one is read once, when its library loads)
REPRODUCIBLE_ENV: dict[str, str] = {
    "ATEN_CPU_CAPABILITY": "default",  # torch's own vectorised CPU kernels: the baseline build, not AVX2 / AVX-512
    "MKL_CBWR": "COMPATIBLE",  # MKL's conditional numerical reproducibility: one code path on every x86 CPU
    "MKL_DYNAMIC": "FALSE",  # MKL may not lower its thread count on its own
    "ONEDNN_MAX_CPU_ISA": "SSE41",  # oneDNN (torch's mkldnn convolutions and matmuls): the oldest x86-64 ISA it has
    "OPENBLAS_CORETYPE": "Nehalem",  # numpy's and scipy's OpenBLAS: SSE4.2 kernels (no FMA), not Haswell / SkylakeX
    "NPY_DISABLE_CPU_FEATURES": _NUMPY_DISPATCH,  # numpy's own SIMD loops (exp, log, sums): the SSE3 baseline
    "OMP_NUM_THREADS": str(REPRODUCIBLE_THREADS),  # torch's intra-op pool, scikit-learn's OpenMP (k-means)
    "MKL_NUM_THREADS": str(REPRODUCIBLE_THREADS),
    "OPENBLAS_NUM_THREADS": str(REPRODUCIBLE_THREADS),
    "CUBLAS_WORKSPACE_CONFIG": ":4096:8",  # deterministic cuBLAS (torch.use_deterministic_algorithms needs it on CUDA)
}
_NUMERIC_LIBRARIES = ("torch", "numpy", "sklearn", "scipy")


def current_mode() -> NumericsMode:
    """The mode this process runs under (``apply_numerics`` set it; a user's own env var is ignored otherwise)."""
    return "reproducible" if os.environ.get(MODE_ENV) == "reproducible" else "native"


def apply_numerics(mode: NumericsMode) -> list[str]:
    """Set this process's numeric environment for ``mode``, before torch / numpy / scikit-learn load.

    ``reproducible`` overrides whatever the outer environment says (an ``ATEN_CPU_CAPABILITY=avx512`` or
    ``OMP_NUM_THREADS=8`` of the user's changes nothing). ``native`` leaves the environment as it is.

    Returns:
        The numeric libraries already loaded when it was called (empty from the CLI): their kernels were
        chosen before the settings, so the caller says so instead of promising reproducible numbers.
    """
    if mode not in ("native", "reproducible"):
        raise ValueError(f"run.numerics must be 'native' or 'reproducible', got {mode!r}")
    os.environ[MODE_ENV] = mode
    if mode == "native":
        return []
    loaded = [name for name in _NUMERIC_LIBRARIES if name in sys.modules]
    os.environ.update(REPRODUCIBLE_ENV)
    configure_torch()  # loads torch now, under the settings above (about a second, this mode only)
    return loaded


def configure_torch() -> None:
    """The torch-level switches of the current mode, in this process (no-op in ``native``)."""
    if current_mode() != "reproducible":
        return
    import torch

    torch.set_num_threads(REPRODUCIBLE_THREADS)
    torch.use_deterministic_algorithms(True)  # raises on an op with no deterministic implementation
    torch.set_float32_matmul_precision("highest")  # no TF32 / bf16 inner products for float32 matmuls
    torch.backends.cudnn.benchmark = False  # benchmark mode times algorithms and keeps the fastest: run-dependent
    torch.backends.cudnn.deterministic = True
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(REPRODUCIBLE_THREADS)  # BLAS / OpenMP pools already loaded (numpy, scipy, sklearn)
    except ImportError:  # scikit-learn brings threadpoolctl; without it the *_NUM_THREADS variables still hold
        pass


def numeric_environment() -> dict[str, Any]:
    """What this process's floats depend on, for the manifest: mode, CPU, ISA level, threads, library builds.

    Torch's facts only where torch is loaded: a stage that never imported it (dataset, split, a cached
    rerun's bookkeeping) has no float from torch's kernels, and importing it for the record alone costs ~3 s
    per process. CUDA facts only when a GPU is in use.
    """
    from importlib import metadata

    env: dict[str, Any] = {"mode": current_mode(), "cpu_model": _cpu_model(),
                           "settings": {k: os.environ[k] for k in sorted(REPRODUCIBLE_ENV) if k in os.environ}}
    for dist in ("torch", "numpy", "scikit-learn", "transformers", "hnswlib"):
        try:
            env[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            env[dist] = None
    env["blas"] = _blas_pools()
    torch = sys.modules.get("torch")
    if torch is None:
        return env
    env["torch_cpu_capability"] = torch.backends.cpu.get_cpu_capability()
    env["torch_threads"] = torch.get_num_threads()
    env["torch_interop_threads"] = torch.get_num_interop_threads()
    env["torch_deterministic"] = torch.are_deterministic_algorithms_enabled()
    env["float32_matmul_precision"] = torch.get_float32_matmul_precision()
    env["mkl"], env["onednn"] = _torch_math_libraries(torch.__config__.show())
    env["cuda"] = _cuda_facts(torch)
    return env


def numerics_fingerprint(env: dict[str, Any] | None) -> dict[str, Any]:
    """The fields of a recorded numeric environment that decide float results (not the CPU's name, which
    two machines with the same kernels may differ in): what ``kept show`` compares between two artifacts."""
    env = env or {}
    fields = ("mode", "torch_cpu_capability", "torch_threads", "torch", "numpy", "scikit-learn", "mkl", "onednn")
    out = {f: env.get(f) for f in fields}
    # the kernels of the BLAS pools, not which pools a stage happened to load (numpy's alone, or scipy's too)
    out["blas"] = sorted({str(p.get("architecture")) for p in env.get("blas") or [] if p.get("architecture")})
    out["settings"] = env.get("settings") or {}
    return out


def _cpu_model() -> str | None:
    import platform

    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def _torch_math_libraries(config: str) -> tuple[str | None, str | None]:
    """MKL's and oneDNN's versions from ``torch.__config__.show()`` (None where torch was built without)."""
    import re

    mkl = onednn = None
    for line in config.splitlines():
        if "Math Kernel Library" in line:  # "... Math Kernel Library Version 2024.2-Product Build 20240605 ..."
            found = re.search(r"Version\s+([\w.]+)", line)
            mkl = found.group(1) if found else line.strip(" -")
        elif "MKL-DNN" in line or "oneDNN" in line:  # "Intel(R) MKL-DNN v3.12.0 (Git Hash ...)"
            found = re.search(r"v(\d+(?:\.\d+)*)", line)
            onednn = found.group(1) if found else line.strip(" -")
    return mkl, onednn


def _blas_pools() -> list[dict[str, Any]]:
    """The BLAS and OpenMP pools loaded in this process (threadpoolctl): library, version, kernels, threads."""
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return []
    return sorted(({"library": p.get("prefix"), "api": p.get("internal_api"), "version": p.get("version"),
                    "architecture": p.get("architecture"), "threads": p.get("num_threads")}
                   for p in threadpool_info()), key=lambda p: (str(p["library"]), str(p["api"])))


def _cuda_facts(torch) -> dict[str, Any] | None:
    """GPU model, driver and library versions and cuDNN switches, or None when CUDA is not in use."""
    if not torch.cuda.is_available():
        return None
    index = torch.cuda.current_device()
    return {"device": torch.cuda.get_device_name(index), "capability": list(torch.cuda.get_device_capability(index)),
            "device_count": torch.cuda.device_count(), "driver": _nvidia_driver(), "cuda": torch.version.cuda,
            "cudnn": torch.backends.cudnn.version(), "cudnn_benchmark": torch.backends.cudnn.benchmark,
            "cudnn_deterministic": torch.backends.cudnn.deterministic,
            "cublas_workspace_config": os.environ.get("CUBLAS_WORKSPACE_CONFIG")}


def _nvidia_driver() -> str | None:
    """The NVIDIA driver version (``550.54.15``) through NVML, which torch's CUDA build ships as nvidia-ml-py."""
    try:
        import pynvml

        pynvml.nvmlInit()
        try:
            version = pynvml.nvmlSystemGetDriverVersion()
        finally:
            pynvml.nvmlShutdown()
        return version.decode() if isinstance(version, bytes) else str(version)
    except Exception:  # noqa: BLE001 - no NVML (a driver without it, or the package absent): not recorded
        return None


def numerics_lines(env: dict[str, Any] | None, quoted: dict[str, Any] | None) -> list[str]:
    """``kept show``'s lines: the artifact's numeric environment, and one line when it differs from the one
    of the run ``quoted`` (a ``kept results`` file, docs/results.json) whose figures the docs print.

    Args:
        env: the artifact manifest's ``environment["numerics"]`` (None: not recorded).
        quoted: the parsed results file, or None when there is none (then nothing is compared).
    """
    if not isinstance(env, dict):
        lines = ["numerics   not recorded (an artifact from before manifests recorded their numeric environment)"]
    else:
        lines = [f"numerics   {describe_numerics(env)}"]
    if not isinstance(quoted, dict) or not isinstance(quoted.get("run"), dict):
        return lines
    where = f"docs/results.json's quoted run ({quoted['run'].get('evaluate', '?')})"
    theirs = quoted.get("numerics")
    if not isinstance(theirs, dict):
        lines.append(f"NOTE       {where} records no numeric environment: its figures may differ from this "
                     "environment's in the last digits (docs/reproducibility.md)")
    elif isinstance(env, dict):
        ours_fp, theirs_fp = numerics_fingerprint(env), numerics_fingerprint(theirs)
        changed = [f"{field} {_short(ours_fp[field])} here, {_short(theirs_fp[field])} there"
                   for field in ours_fp if ours_fp[field] != theirs_fp[field]
                   and not (field == "blas" and not (ours_fp[field] and theirs_fp[field]))]
        if changed:
            lines.append(f"NOTE       computed under another numeric environment than {where}: {'; '.join(changed)}")
    return lines


def describe_numerics(env: dict[str, Any]) -> str:
    """One line: mode, CPU, kernel level, threads, library versions and the GPU (or its absence)."""
    cuda = env.get("cuda")
    gpu = (f"GPU {cuda.get('device')} (driver {cuda.get('driver')}, CUDA {cuda.get('cuda')})" if isinstance(cuda, dict)
           else "no GPU")
    threads = env.get("torch_threads", "?")
    return (f"{env.get('mode', '?')} mode; {env.get('cpu_model') or '?'}, torch {env.get('torch_cpu_capability', '?')} "
            f"kernels on {threads} thread{'' if threads == 1 else 's'}; torch {env.get('torch')}, numpy {env.get('numpy')}, "
            f"MKL {env.get('mkl')}, oneDNN {env.get('onednn')}, transformers {env.get('transformers')}, "
            f"hnswlib {env.get('hnswlib')}; {gpu}")


def _short(value: Any, limit: int = 80) -> str:
    text = str(value)
    return text if len(text) <= limit else text[:limit] + "..."
