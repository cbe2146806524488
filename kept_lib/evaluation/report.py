"""The evaluation report: one self-contained HTML page (images as base64 PNG) and a Markdown twin.

For each chosen clip: the CAM_FRONT frame at t0 with the GT (green) and the prediction (red) projected
through the camera calibration, and a bird's-eye view with the future agent boxes and both trajectories.
Plus per-horizon charts of L2 and collision for every method. Matplotlib with the Agg backend only.
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from kept_lib.dataset import get_dataroot
from kept_lib.dataset.paths import path_inside
from kept_lib.evaluation.collision import ClipAgents, box_corners  # noqa: E402
from kept_lib.engine.context import StageInputError  # noqa: E402

GT_COLOR, PRED_COLOR = "#1a9641", "#d7191c"
OVERLAY_COLORS = ["#2c7bb6", "#fdae61", "#984ea3", "#636363"]


# --------------------------------------------------------------------------------------------- geometry


def project_to_image(points_ego: np.ndarray, calib: dict, min_depth: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Project ego-frame points into the camera image.

    Args:
        points_ego: [P, 3] points in the ego frame (x forward, y left, z up; z = 0 is the ground).
        calib: nuScenes calibrated_sensor record: ``translation`` [3], ``rotation`` [4] (w, x, y, z,
            sensor → ego), ``camera_intrinsic`` [3, 3].
        min_depth: points closer than this (m, along the optical axis) are dropped.

    Returns:
        ([P, 2] pixel coordinates, [P] bool in front of the camera).
    """
    from nuscenes.utils.geometry_utils import view_points
    from pyquaternion import Quaternion

    R = Quaternion(calib["rotation"]).rotation_matrix  # sensor -> ego
    t = np.asarray(calib["translation"], np.float64)
    cam = R.T @ (np.asarray(points_ego, np.float64) - t).T  # (3, P) camera frame
    front = cam[2] > min_depth
    uv = view_points(cam, np.asarray(calib["camera_intrinsic"], np.float64), normalize=True)[:2].T
    return uv, front


def _with_origin(traj: np.ndarray) -> np.ndarray:
    return np.concatenate([np.zeros((1, 2)), np.asarray(traj, np.float64)], 0)


# ---------------------------------------------------------------------------------------------- figures


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def render_camera(image_path: Path, calib: dict, gt: np.ndarray, pred: np.ndarray, label: str = "KEPT") -> bytes:
    """CAM_FRONT at t0 with the GT (green) and prediction (red) waypoints on the ground plane. Returns PNG bytes."""
    from PIL import Image

    try:
        with Image.open(image_path) as im:
            img = np.asarray(im.convert("RGB"))
    except FileNotFoundError:
        raise StageInputError(f"report image {image_path} does not exist") from None
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
        raise StageInputError(f"report image {image_path} is not a readable image (corrupt or truncated?): {e}") from None
    h, w = img.shape[:2]
    fig, ax = plt.subplots(figsize=(6.4, 6.4 * h / w))
    ax.imshow(img)
    # The prediction first and wide, the GT on top, dashed with a white edge: where they coincide (a good
    # prediction) both stay visible instead of the GT vanishing under the prediction's line.
    for traj, color, name, style in ((pred, PRED_COLOR, label, dict(ls="-", lw=3.5, ms=5, zorder=2)),
                                     (gt, GT_COLOR, "GT", dict(ls="--", lw=2.0, ms=4, zorder=3, mec="white"))):
        pts = _with_origin(traj)
        uv, front = project_to_image(np.c_[pts, np.zeros(len(pts))], calib)
        uv = uv[front]
        if len(uv):
            ax.plot(uv[:, 0], uv[:, 1], marker="o", color=color, label=name, **style)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.axis("off")
    ax.legend(loc="upper right", fontsize=8)
    return _png(fig)


def render_bev(agents: ClipAgents, gt: np.ndarray, preds: dict[str, np.ndarray], kept_label: str,
               ego_length: float = 4.084, ego_width: float = 1.85, ego_center_ahead: float = 1.485793) -> bytes:
    """Bird's-eye view (x forward is up, y left is left): agents at +0.5 s (solid) and +3.0 s (faint), trajectories."""
    fig, ax = plt.subplots(figsize=(4.2, 5.2))
    for t, alpha in ((0, 0.55), (len(agents.boxes) - 1, 0.18)):
        b, cats = agents.boxes[t], agents.categories[t]
        for box, cat in zip(b, cats):
            corners = box_corners(box[None])[0]
            color = "#4d4d4d" if str(cat).startswith("vehicle") else "#e08214"
            ax.add_patch(Polygon(np.c_[-corners[:, 1], corners[:, 0]], closed=True, fc=color, ec="k", alpha=alpha, lw=0.5))
    ego = box_corners(np.array([[ego_center_ahead, 0.0, 0.0, ego_length, ego_width]]))[0]
    ax.add_patch(Polygon(np.c_[-ego[:, 1], ego[:, 0]], closed=True, fc="#9ecae1", ec="#08519c", lw=1))
    # Overlays first, then the prediction, then the GT on top (dashed, white-edged markers): a GT that a
    # good prediction covers stays visible.
    lines = [(p, c, m, dict(ls="-", lw=1.2, zorder=2))
             for (m, p), c in zip(((m, p) for m, p in preds.items() if m != kept_label), OVERLAY_COLORS)]
    lines.append((preds[kept_label], PRED_COLOR, kept_label, dict(ls="-", lw=3.0, zorder=3)))
    lines.append((gt, GT_COLOR, "GT", dict(ls="--", lw=1.8, zorder=4, mec="white")))
    pts_all = [np.zeros((1, 2))]
    for traj, color, name, style in lines:
        pts = _with_origin(traj)
        pts_all.append(pts)
        ax.plot(-pts[:, 1], pts[:, 0], marker="o", color=color, ms=3, label=name, **style)
    pts_all = np.concatenate(pts_all)
    span = max(20.0, float(np.nanmax(np.abs(pts_all))) + 8.0)
    ax.set_xlim(-span / 2, span / 2)
    ax.set_ylim(-8, span)
    ax.set_aspect("equal")
    ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{-v + 0.0:g}"))  # show y (left +)
    ax.set_xlabel("y left (m)")
    ax.set_ylabel("x forward (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    return _png(fig)


def _upper_limit(curves: dict[str, np.ndarray], keep: str | None = None, floor: float = 1.0) -> tuple[float, list[str]]:
    """A y-axis top that keeps most curves readable: a method whose peak is over twice every other method's
    (stay still's 25 m beside 1-5 m) is left off the scale, unless it is ``keep`` (KEPT, the method the
    report is about, is always on it). The top is at least ``floor``. Returns (top, the methods left off)."""
    peaks = {m: float(np.nanmax(v)) for m, v in curves.items() if np.isfinite(v).any()}
    if not peaks:
        return floor, []
    ordered = sorted(peaks.values())
    off = [m for m, v in peaks.items()
           if m != keep and len(ordered) > 2 and v > 2 * ordered[-2] and v == ordered[-1]]
    top = max(v for m, v in peaks.items() if m not in off)
    return max(top * 1.15, floor), off


def _draw_per_step(ax, frame: pd.DataFrame, column: str, title: str, first: str | None) -> None:
    curves = {m: g[column].to_numpy(float) for m, g in frame.groupby("method", sort=False)}
    top, off = _upper_limit(curves, keep=first)
    for m, g in frame.groupby("method", sort=False):
        ax.plot(g["time_s"], g[column], "-o", ms=3, lw=2.8 if m == first else 1.2, label=m,
                zorder=3 if m == first else 2)
    ax.set_ylim(0, top)
    notes = ", ".join(f"{m} up to {np.nanmax(curves[m]):.1f}" for m in off)
    ax.set_title(title + (f"\n(off scale: {notes})" if notes else ""), fontsize=10)
    ax.set_xlabel("horizon (s)")
    ax.grid(alpha=0.3)


def horizon_panels(per_step: pd.DataFrame) -> list[tuple[str, str, pd.DataFrame]]:
    """The panels of the per-horizon figure as (column, title, rows): an L2 panel per distinct set of scored
    points (protocols that score the same points give the same L2 curves: drawn once, their names in the
    title), then a collision panel per protocol."""
    protocols = list(dict.fromkeys(per_step["protocol"]))
    l2_groups: list[tuple[list[str], pd.DataFrame]] = []
    for proto in protocols:
        d = per_step[per_step["protocol"] == proto]
        for names, frame in l2_groups:
            if len(frame) == len(d) and np.allclose(frame["L2"].to_numpy(float), d["L2"].to_numpy(float), equal_nan=True):
                names.append(proto)
                break
        else:
            l2_groups.append(([proto], d))
    panels = [("L2", f"L2 per step (m): {', '.join(names)}", frame) for names, frame in l2_groups]
    return panels + [("Col", f"collision per step (%): {proto} grid", per_step[per_step["protocol"] == proto])
                     for proto in protocols]


def render_horizon_charts(per_step: pd.DataFrame) -> bytes:
    """Per-step L2 (m) and collision (%) of every method as one PNG (panels: ``horizon_panels``). A method
    far above all others is left off the scale (its peak in the legend), so the methods compared stay readable."""
    panels = horizon_panels(per_step)
    first = per_step["method"].iloc[0] if len(per_step) else None  # KEPT comes first: drawn bold
    cols = min(3, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.4 * rows), squeeze=False)
    for ax, (column, title, frame) in zip(axes.flat, panels):
        _draw_per_step(ax, frame, column, title, first)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=8, loc="lower center", ncol=min(5, len(labels)), bbox_to_anchor=(0.5, -0.02 * rows - 0.06))
    fig.tight_layout()
    return _png(fig)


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
    if kept_info.get("latency_s_mean") is not None:
        h.append(f"<p>{kept_label} mean generation latency: {kept_info['latency_s_mean']:.3f} s per clip.</p>")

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
