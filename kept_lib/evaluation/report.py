"""The evaluation report: one self-contained HTML page (images as base64 PNG) and a Markdown twin.

For each chosen clip: the CAM_FRONT frame at t0 with the GT (green) and the prediction (red) projected
through the camera calibration, and a bird's-eye view with the future agent boxes and both trajectories.
Plus per-horizon charts of L2 and collision for every method (the figures: report_figures.py).
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

import numpy as np
import pandas as pd

from kept_lib.dataset import get_dataroot
from kept_lib.dataset.paths import path_inside
from kept_lib.evaluation.collision import ClipAgents
from kept_lib.evaluation.report_figures import render_bev, render_camera, render_horizon_charts


# ----------------------------------------------------------------------------------------------- pages

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:24px;color:#222;max-width:1200px}
h1{font-size:22px}h2{font-size:18px;margin-top:28px;border-bottom:1px solid #ddd}
table{border-collapse:collapse;font-size:12px;margin:8px 0}
th,td{border:1px solid #ccc;padding:3px 7px;text-align:right}th{background:#f3f3f3}
td:first-child,td:nth-child(2){text-align:left}
.clip{display:flex;gap:12px;align-items:flex-start;flex-wrap:wrap;margin-bottom:16px}
.clip img{border:1px solid #ddd}.note{color:#666;font-size:12px}
.tablewrap{max-width:100%;overflow-x:auto}img.wide{max-width:100%;height:auto}
"""


def _img_tag(png: bytes, alt: str, width: int | None = None, css_class: str | None = None) -> str:
    w = f' width="{width}"' if width else ""
    c = f' class="{css_class}"' if css_class else ""
    return f'<img alt="{html.escape(alt)}"{w}{c} src="data:image/png;base64,{base64.b64encode(png).decode()}">'


COUNT_COLUMNS = ("n_samples", "n_failed", "n_fallback_used")  # whole numbers: never printed as 0.00
BOOKKEEPING_COLUMNS = ("input_protocol", "ego_status", "gt_command", "n_samples", "n_failed", "parse_rate",
                       "n_fallback_used", "failure_policy")


def report_tables(table: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame | None]:
    """The report's two tables, not one 20 columns wide that runs off a laptop's page: the numbers a reader
    compares (protocol, method with its marks, L2 and collision per horizon), then how each row was made and
    scored (input protocol, sample counts, failures; None if the table has none of those columns)."""
    from kept_lib.evaluation.tables import METRIC_COLUMNS, marked_name

    metrics = table[["protocol", "method", *METRIC_COLUMNS, *[c for c in ("ColOBB_avg",) if c in table.columns]]].copy()
    metrics["method"] = [marked_name(r) for _, r in table.iterrows()]
    columns = [c for c in BOOKKEEPING_COLUMNS if c in table.columns]
    if not columns:
        return metrics, None
    rows = table[["protocol", "method", *columns]].copy()
    rows["method"] = metrics["method"]
    per_method = rows.drop(columns="protocol").astype(str).drop_duplicates()
    if len(per_method) == rows["method"].nunique():  # the same under every protocol: once per method
        return metrics, rows.drop(columns="protocol").loc[per_method.index]
    return metrics, rows


def _html_table(df: pd.DataFrame) -> str:
    """A table that scrolls sideways inside the page rather than running off it (``.tablewrap``)."""
    df = df.copy()
    for c in COUNT_COLUMNS:
        if c in df.columns:
            df[c] = [("–" if pd.isna(v) else str(int(v))) for v in df[c]]
    body = df.to_html(index=False, float_format=lambda v: f"{v:.2f}", na_rep="–", border=0, escape=True)
    return f"<div class='tablewrap'>{body}</div>"


def render_report(
    out_dir: Path,
    *,
    table: pd.DataFrame,
    per_step: pd.DataFrame,
    object_level: pd.DataFrame | None,
    sample_set: dict,
    clips: pd.DataFrame,
    preds: dict[str, np.ndarray],
    agents: list[ClipAgents],
    report_clip_ids: list[str],
    overlay_methods: list[str],
    kept_label: str,
    dataset_view=None,
    kept_info: dict | None = None,
    provenance: dict | None = None,
) -> dict[str, Path]:
    """Write ``report.html``, ``report.md`` and ``figures/*.png`` under ``out_dir``.

    Args:
        table: the evaluate table (``table.parquet``). per_step: ``per_step.parquet``.
        object_level: ``object_level.parquet`` or None. sample_set: ``sample_set.json``.
        clips: the scored clips (rows aligned with ``preds`` and ``agents``).
        preds: method -> [N, 6, 2]. agents: N ``ClipAgents``.
        report_clip_ids: clips to draw. overlay_methods: baselines drawn beside KEPT in the BEV.
        dataset_view: the dataset artifact (for images and camera calibration); None skips camera frames.
        provenance: ``kept_lib.evaluation.provenance.evaluation_provenance`` of this result, shown first.

    Returns:
        ``{"html": path, "md": path}``.
    """
    from kept_lib.evaluation.tables import input_protocol_line, table_markdown
    from kept_lib.input_protocol import MARKS_LEGEND

    out_dir = Path(out_dir)
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    kept_info = kept_info or {}
    title = f"KEPT evaluation — subset {sample_set['subset']}"
    h = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title><style>{_CSS}</style></head><body>",
         f"<h1>{html.escape(title)}</h1>"]
    md = [f"# {title}", ""]
    if provenance is not None:
        from kept_lib.evaluation.provenance import provenance_html, provenance_markdown

        h.append(provenance_html(provenance))
        md.append(provenance_markdown(provenance))

    counts = (f"Scored <b>{sample_set['n_evaluated']}</b> of {sample_set['n_subset_clips']} clips "
              f"({sample_set['n_predicted']} predicted, {sample_set['n_complete_future']} with a complete 3 s future). "
              f"{kept_label} failures: <b>{sample_set['n_failed']}</b>, scored as <code>{sample_set['failure_policy']}</code>"
              + _failure_details(sample_set) + ". "
              "Clips whose GT itself collides on the grid (excluded steps): "
              + ", ".join(f"{k} {v}" for k, v in sample_set["n_clips_with_gt_collision"].items()) + ".")
    h.append(f"<p>{counts}</p>")
    md += [counts.replace("<b>", "**").replace("</b>", "**").replace("<code>", "`").replace("</code>", "`"), ""]
    protocol_line = input_protocol_line(kept_label, kept_info.get("input_protocol"))
    h.append(f"<p>{html.escape(protocol_line).replace('`', '')}</p>")
    md += [protocol_line, ""]

    h.append("<h2>Metrics (L2 in m, collision in %)</h2>")
    metrics, bookkeeping = report_tables(table)
    h.append(_html_table(metrics))
    if bookkeeping is not None:
        h.append("<h3>How each row was made and scored</h3>")
        h.append(_html_table(bookkeeping))
    h.append(f"<p class='note'>{html.escape(MARKS_LEGEND).replace('`', '')}.</p>")
    h.append("<p class='note'>NoAvg (UniAD): value at the horizon. TemAvg (ST-P3/VAD): mean of the 0.5 s steps up "
             "to the horizon. Collision: per sample and step on a 200×200 BEV grid at 0.5 m, steps where the GT "
             "itself collides excluded, each protocol in its official grid frame. ColOBB: <code>kept_obb</code>, KEPT's own "
             "oriented-box polygon overlap (not a published metric).</p>")
    md.append(table_markdown(table, "Metrics"))
    if object_level is not None:
        ol = object_level.drop(columns=["per_step"])
        h += ["<h2>KEPT reference code's object-level cumulative ratio (comparison only)</h2>", _html_table(ol),
              "<p class='note'>Colliding boxes / annotated boxes accumulated over steps; not comparable with the "
              "per-sample rate above.</p>"]
        md += ["### Object-level cumulative ratio (comparison only, %)", "", ol.to_markdown(index=False, floatfmt=".3f")
               if _has_tabulate() else ol.to_string(index=False), ""]

    h.append("<h2>Per-horizon charts</h2>")
    md += ["## Per-horizon charts", ""]
    png = render_horizon_charts(per_step[per_step["protocol"].isin(table["protocol"].unique())])
    (fig_dir / "horizons.png").write_bytes(png)
    h.append(_img_tag(png, "per-horizon L2 and collision", None, css_class="wide"))
    md += ["![per-horizon L2 and collision](figures/horizons.png)", ""]

    h.append("<h2>Clips</h2>")
    md += ["## Clips", ""]
    ids = clips["clip_id"].tolist()
    calibs: dict[str, dict] = {}
    dataroot = None
    if dataset_view is not None and report_clip_ids:
        from kept_lib.evaluation import data as D

        dataroot, version = get_dataroot(dataset_view)
        files = [clips.loc[ids.index(c), "front_paths"][-1] for c in report_clip_ids if "front_paths" in clips.columns]
        calibs = D.front_calibrations(dataroot, version, files) if files else {}
    for cid in report_clip_ids:
        i = ids.index(cid)
        gt = np.stack([np.asarray(clips.loc[i, "fut_x"], float), np.asarray(clips.loc[i, "fut_y"], float)], -1)
        ade = float(np.linalg.norm(preds[kept_label][i] - gt, axis=-1).mean())
        failure = next((f["reason"] for f in sample_set["failures"] if f["clip_id"] == cid), None)
        head = f"{cid} — {kept_label} ADE {ade:.2f} m, speed {float(clips.loc[i, 'speed_mps']):.1f} m/s" + (
            f", FAILED ({failure}; scored as {sample_set['failure_policy']})" if failure else "")
        h.append(f"<h3>{html.escape(head)}</h3><div class='clip'>")
        md += [f"### {head}", ""]
        slug = cid.replace("/", "_")
        if dataroot is not None and "front_paths" in clips.columns:
            fname = clips.loc[i, "front_paths"][-1]
            img = path_inside(dataroot, fname, f"clips table, clip {cid!r}, field front_paths")
            if fname in calibs and img.is_file():
                png = render_camera(img, calibs[fname], gt, preds[kept_label][i], kept_label)
                (fig_dir / f"cam_{slug}.png").write_bytes(png)
                h.append(_img_tag(png, f"CAM_FRONT {cid}", 560))
                md += [f"![CAM_FRONT](figures/cam_{slug}.png)", ""]
            else:
                h.append(f"<p class='note'>no CAM_FRONT image or calibration for {html.escape(str(fname))}</p>")
        sub = {kept_label: preds[kept_label][i], **{m: preds[m][i] for m in overlay_methods}}
        png = render_bev(agents[i], gt, sub, kept_label)
        (fig_dir / f"bev_{slug}.png").write_bytes(png)
        h.append(_img_tag(png, f"BEV {cid}", 340))
        md += [f"![BEV](figures/bev_{slug}.png)", ""]
        h.append("</div>")
    h.append("<p class='note'>Green: ground truth; red: prediction; both from the t0 ego pose, projected on the "
             "ground plane (z = 0) through the CAM_FRONT calibration. BEV: grey vehicles, orange humans, solid at "
             "+0.5 s and faint at +3.0 s; blue box: the ego footprint at t0.</p></body></html>")
    paths = {"html": out_dir / "report.html", "md": out_dir / "report.md"}
    paths["html"].write_text("\n".join(h), encoding="utf-8")
    paths["md"].write_text("\n".join(md), encoding="utf-8")
    return paths


def _failure_details(sample_set: dict) -> str:
    """`` (parse rate 0.800; by reason: truncated 1; 1 predict fallback not scored)`` from sample_set.json."""
    if sample_set.get("parse_rate") is None:
        return ""
    by = ", ".join(f"{html.escape(str(k))} {v}" for k, v in sample_set.get("failures_by_reason", {}).items()) or "none"
    fb = sample_set.get("n_fallback_used")
    fallback = "" if fb is None else f"; predict filled {fb} with its fallback, not scored as the model's answer"
    return f" (parse rate <b>{sample_set['parse_rate']:.3f}</b>; by reason: {by}{fallback})"


def _has_tabulate() -> bool:
    try:
        import tabulate  # noqa: F401
    except ImportError:
        return False
    return True
