"""What an evaluation result is: its artifact key, config digest, dataset, backbone and decoding, from manifests only.

The report (written inside the evaluate stage) and ``kept show evaluate`` (reading a stored artifact) both
call ``evaluation_provenance`` with the evaluate artifact's key, its resolved config sections and its
parents' manifests, so the two always say the same thing. A result of the tiny demo backbone (random weights)
carries a banner: its numbers test the pipeline, they are not the paper's.
"""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

from kept_lib.engine.artifact_keys import digest
from kept_lib.vlm.config import GRAFT_PRESETS

TINY_BANNER = ("Demo model: the tiny randomly initialised Qwen2-VL built by the backbone stage (vlm.model=tiny), "
               "fine-tuned for minutes on CPU. These numbers check that the pipeline works end to end; they are "
               "not a reproduction of the paper's results.")


def _dataset(manifest: dict[str, Any] | None) -> dict[str, Any]:
    cfg = ((manifest or {}).get("config") or {}).get("dataset")
    if not isinstance(cfg, dict):
        return {"kind": "unknown", "text": "unknown (the dataset artifact names no dataset config)"}
    if cfg.get("source") == "nuscenes":
        return {"kind": "nuscenes", "version": cfg.get("version"), "dataroot": cfg.get("dataroot"),
                "text": f"nuScenes {cfg.get('version')} at {cfg.get('dataroot')}"}
    world = cfg.get("synthetic") or {}
    return {"kind": "synthetic", "version": world.get("version"), "seed": world.get("seed"),
            "n_scenes": world.get("n_scenes"),
            "text": (f"synthetic nuScenes-format world {world.get('version')} ({world.get('n_scenes')} scenes, "
                     f"seed {world.get('seed')}), not real driving data")}


def _backbone(manifest: dict[str, Any] | None) -> dict[str, Any]:
    vlm = ((manifest or {}).get("config") or {}).get("vlm")
    model = vlm.get("model") if isinstance(vlm, dict) else None
    if model is None:
        return {"kind": "unknown", "model": None, "text": "unknown (the predict artifact names no vlm config)"}
    if model == "tiny":
        return {"kind": "tiny", "model": "tiny", "text": ("tiny Qwen2-VL from random weights (demo backbone, vlm.model=tiny; first trained on a "
                                                               "generated kinematics corpus when the pretrain stage is on, the default)")}
    if model in GRAFT_PRESETS or str(model).lower().endswith(".gguf"):  # kept_lib.vlm.graft: a pretrained LM
        source = GRAFT_PRESETS[model][1] if model in GRAFT_PRESETS else str(model)
        return {"kind": "graft", "model": model,
                "text": (f"{model}: the pretrained language model of {Path(source).name} grafted onto a Qwen2-VL "
                         "with a vision tower and projector from a seeded init (vlm.model, kept_lib/vlm/graft.py)")}
    return {"kind": "checkpoint", "model": model, "text": f"{Path(str(model)).name} (local checkpoint {model})"}


#: How each number of the answer is chosen (``predict.number_choice``); "token" is the paper's decoding.
NUMBER_CHOICE_TEXT = {
    "token": "each number the model's most likely token (number_choice token, the paper's decoding)",
    "median": ("each number the median of the model's distribution over whole-number tokens (number_choice median, "
               "ours; the paper takes the most likely token)"),
    "mean": ("each number the token nearest the mean of the model's distribution over whole-number tokens "
             "(number_choice mean, ours; the paper takes the most likely token)"),
}


def _decoding(manifest: dict[str, Any] | None) -> dict[str, Any]:
    predict = ((manifest or {}).get("config") or {}).get("predict")
    if not isinstance(predict, dict):
        return {"kind": "unknown", "text": "unknown (the predict artifact names no predict config)"}
    # predict artifacts from before number_choice existed decoded every number with generate(): "token"
    choice = predict.get("number_choice", "token")
    how = "sampling" if predict.get("do_sample") else "greedy"
    grammar = "JSON grammar on" if predict.get("constrained") else "JSON grammar off"
    choice_text = NUMBER_CHOICE_TEXT.get(choice, f"number_choice {choice}")
    return {"kind": how, "number_choice": choice, "constrained": bool(predict.get("constrained")),
            "text": f"{how}, {grammar}, {choice_text}"}


#: How many of a run's differences from the defaults the report lists in full (provenance.json has them all).
SHOWN_DIFFERENCES = 12


def evaluation_provenance(key: str, config: dict[str, Any], parents: dict[str, dict[str, Any] | None],
                          run: dict[str, Any] | None = None) -> dict[str, Any]:
    """Describe one evaluate artifact.

    Args:
        key: the evaluate artifact's key ("" when evaluated outside the store).
        config: its resolved config sections (the manifest's ``config``: ``{"evaluate": {...}}``).
        parents: parent stage -> that parent's manifest (``predict`` and ``dataset`` are read; None if absent).
        run: the run computing it (``StageContext.run``: whole-config digest, differences from the defaults,
            code version, machine); its machine is left out, as is the date: the report is a content file,
            and a key names one set of bytes on any machine at any time (docs/reproducibility.md); the
            manifest has both. None or {}: evaluated outside a run.

    Returns:
        ``{"key", "config_digest", "predict_key", "dataset": {...,"text"}, "backbone": {...,"text"},
        "decoding": {...,"text"}, "demo_backbone": bool, "banner": str | None}``; ``config_digest`` is the 8-digit digest ``kept lineage``
        prints for the artifact (``kept config --digest`` finds it).
    """
    predict, dataset = parents.get("predict"), parents.get("dataset")
    backbone = _backbone(predict)
    tiny = backbone["kind"] == "tiny"
    return {
        "key": key,
        "config_digest": digest(config, 8),
        "predict_key": (predict or {}).get("key"),
        "dataset": _dataset(dataset),
        "backbone": backbone,
        "decoding": _decoding(predict),
        "demo_backbone": tiny,
        "banner": TINY_BANNER if tiny else None,
        "run": {k: v for k, v in run.items() if k != "machine"} if run else None,
    }


def _run_rows(p: dict[str, Any]) -> list[tuple[str, str]]:
    """What tells this result's run from another's: run config digest, overrides, date, code, machine."""
    run = p.get("run")
    if not run:
        return [("run", "no run config recorded (evaluated outside a pipeline run, or by an older kept)")]
    differences = run.get("differences_from_defaults") or []
    shown = " ".join(differences[:SHOWN_DIFFERENCES]) or "none (the defaults, as `kept config` prints them)"
    if len(differences) > SHOWN_DIFFERENCES:
        shown += f" ... and {len(differences) - SHOWN_DIFFERENCES} more (provenance.json lists them all)"
    return [("run config digest", f"{run.get('config_digest')} (the whole config, as `kept plan` prints it)"),
            ("changes", f"{shown} (every field that differs from the defaults: the run's config files and overrides)"),
            ("code version", f"{run.get('code_version')} (the evaluate stage)"),
            ("made", "date, machine and numeric environment: the artifact's manifest (`kept show evaluate`)")]


def provenance_lines(p: dict[str, Any]) -> list[str]:
    """Plain-text lines (``kept show evaluate``, table.md)."""
    lines = [
        f"artifact   evaluate/{p['key'] or '(not in a store)'}",
        f"config     digest {p['config_digest']} (the evaluate section; `kept config --digest {p['config_digest']}`)",
        f"dataset    {p['dataset']['text']}",
        f"backbone   {p['backbone']['text']}" + (f"  (predict/{p['predict_key'][:12]})" if p.get("predict_key") else ""),
        f"decoding   {p['decoding']['text']}",
        *(f"{name.split()[0] if name != 'run config digest' else 'run':<10} {value}" for name, value in _run_rows(p)),
    ]
    if p.get("banner"):
        lines.append(f"NOTE       {p['banner']}")
    return lines


def provenance_html(p: dict[str, Any]) -> str:
    """A block for the top of report.html: a banner for the demo backbone, then the provenance table."""
    rows = [("artifact", f"evaluate/{p['key'] or '(not in a store)'}"),
            ("config digest", f"{p['config_digest']} (evaluate section)"),
            ("dataset", p["dataset"]["text"]), ("backbone", p["backbone"]["text"]), ("decoding", p["decoding"]["text"])]
    if p.get("predict_key"):
        rows.append(("predictions", f"predict/{p['predict_key']}"))
    rows += _run_rows(p)
    body = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(str(v))}</td></tr>" for k, v in rows)
    banner = (f"<div class='banner' style='background:#fff3cd;border:2px solid #d39e00;padding:10px 14px;"
              f"font-weight:600;margin:10px 0'>{html.escape(p['banner'])}</div>" if p.get("banner") else "")
    return f"{banner}<table class='provenance'>{body}</table>"


def provenance_markdown(p: dict[str, Any]) -> str:
    """The same block in Markdown (report.md, table.md)."""
    out = [f"> **{p['banner']}**", ""] if p.get("banner") else []
    out += [f"- artifact: `evaluate/{p['key'] or '(not in a store)'}`", f"- config digest: `{p['config_digest']}` (evaluate section)",
            f"- dataset: {p['dataset']['text']}", f"- backbone: {p['backbone']['text']}",
            f"- decoding: {p['decoding']['text']}", *(f"- {name}: {value}" for name, value in _run_rows(p)), ""]
    return "\n".join(out)
