"""Trajectory baselines scored beside KEPT, and the ``baselines`` stage.

All baselines predict 6 waypoints (0.5 … 3.0 s) in the t0 ego frame (x forward, y left, m):

- ``stay_still``: every waypoint at the origin.
- ``constant_velocity_current_speed``: the t0 speed (ego status) along the t0 heading (+x): x_t = v·t, y_t = 0.
- ``constant_velocity_last_displacement``: the last history displacement (t0-0.5 s → t0, a 2-D vector in
  the t0 frame) repeated every 0.5 s: (x, y)_k = k·d. Reads past positions only (no ego status); it is also
  predict's ``on_failure`` fallback.
- ``constant_velocity_yaw_rate`` (CTRV): speed and yaw rate held; x = v/ω·sin ωt, y = v/ω·(1 − cos ωt).
- ``ego_mlp`` (AD-MLP style, uses ego status): MLP on the past trajectory, past speeds and the ego status
  (speed, forward/left acceleration, yaw rate) → the 6 future waypoints; trained with an L1 loss on the
  finetune subset; weights as safetensors.
- ``traj_mlp`` (no ego status): the same MLP on the past trajectory only (AD-MLP's "past trajectory only").
- ``retrieval_top1`` / ``retrieval_mean_topk``: the future of the nearest knowledge-base clip, or the mean
  of the K nearest (retrieve artifact; no neighbour comes from the query's own scene).

Stage entry point: ``run_baselines_stage(ctx)``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from kept_lib.evaluation import data as D
from kept_lib.evaluation.config import BaselinesConfig, EgoMLPConfig
from kept_lib.input_protocol import INPUT_PROTOCOLS
from kept_lib.stage_api import StageContext, StageInputError

TIMES_S = 0.5 * np.arange(1, 7)  # [6] waypoint times
BASELINE_INPUTS = {
    "stay_still": "no_command",  # reads nothing
    "constant_velocity_current_speed": "ego_no_command",  # t0 speed
    "constant_velocity_last_displacement": "no_command",  # past positions t0-0.5, t0
    "constant_velocity_yaw_rate": "ego_no_command",  # t0 speed and yaw rate
    "ego_mlp": "ego_no_command",  # past trajectory, past speeds, t0 ego status
    "traj_mlp": "no_command",  # past trajectory only
    "retrieval_top1": "no_command",  # the front frames (through the encoder)
    "retrieval_mean_topk": "no_command",
}
"""The input protocol (``kept_lib.input_protocol``) of what each baseline reads; none reads the command."""
USES_EGO_STATUS = {m: INPUT_PROTOCOLS[p].ego_status for m, p in BASELINE_INPUTS.items()}
"""Whether each baseline reads the t0 ego status (v, a, yaw rate); the table's ego-status column (``*``)."""


# --------------------------------------------------------------------------------- analytic baselines


def stay_still(n: int) -> np.ndarray:
    """[n, 6, 2] zeros."""
    return np.zeros((n, 6, 2))


def constant_velocity_current_speed(speed: np.ndarray) -> np.ndarray:
    """The t0 speed held along the t0 heading (+x): x_t = v·t, y_t = 0 (reads the ego status).

    Args:
        speed: [N] m/s at t0 (``speed_mps``).

    Returns:
        [N, 6, 2] waypoints.
    """
    speed = np.asarray(speed, np.float64)
    return np.stack([speed[:, None] * TIMES_S, np.zeros((len(speed), 6))], -1)


def constant_velocity_last_displacement(hist_x: np.ndarray, hist_y: np.ndarray) -> np.ndarray:
    """The last history displacement (t0-0.5 s → t0) repeated at every 0.5 s step (reads past positions only).

    The displacement is the 2-D vector from the t0-0.5 s pose to the origin in the t0 frame, so a car
    that was drifting sideways keeps drifting; a standing car stays standing.

    Args:
        hist_x, hist_y: [N, 7] past positions t0-3.0 … t0 in the t0 frame (the last is the origin), or [7].

    Returns:
        [N, 6, 2] waypoints (``[6, 2]`` for one [7] history).
    """
    hx, hy = np.asarray(hist_x, np.float64), np.asarray(hist_y, np.float64)
    one = hx.ndim == 1
    hx, hy = np.atleast_2d(hx), np.atleast_2d(hy)
    d = np.stack([hx[:, -1] - hx[:, -2], hy[:, -1] - hy[:, -2]], -1)  # [N, 2] metres per 0.5 s step
    out = np.arange(1, 7)[None, :, None] * d[:, None, :]  # [N, 6, 2]
    return out[0] if one else out


def constant_velocity_yaw_rate(speed: np.ndarray, yaw_rate: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    """Constant speed and yaw rate (CTRV) from the t0 pose; straight CV where |yaw rate| < eps.

    Args:
        speed: [N] m/s.
        yaw_rate: [N] rad/s, positive = turning left.
        eps: rad/s threshold for the straight-line limit.

    Returns:
        [N, 6, 2] waypoints.
    """
    v = np.asarray(speed, np.float64)[:, None]
    w = np.asarray(yaw_rate, np.float64)[:, None]
    t = TIMES_S[None]
    turning = np.abs(w) >= eps
    w_safe = np.where(turning, w, 1.0)
    x = np.where(turning, v / w_safe * np.sin(w_safe * t), v * t)
    y = np.where(turning, v / w_safe * (1 - np.cos(w_safe * t)), 0.0)
    return np.stack([x, y], -1)


def retrieval_mean(neigh_x: np.ndarray, neigh_y: np.ndarray, k: int | None) -> np.ndarray:
    """Mean future of the top-``k`` neighbours (k = 1: the top-1 neighbour's future).

    Args:
        neigh_x, neigh_y: [N, K, 6] neighbour futures (best first).
        k: neighbours to average; None: all K.

    Returns:
        [N, 6, 2].
    """
    k = neigh_x.shape[1] if k is None else min(k, neigh_x.shape[1])
    return np.stack([neigh_x[:, :k].mean(1), neigh_y[:, :k].mean(1)], -1)


# ------------------------------------------------------------------------------------------ MLP baseline


def mlp_features(clips: pd.DataFrame, use_ego_status: bool, where: str = "clips") -> np.ndarray:
    """Input features of the MLP baselines.

    Past waypoints t0-3.0 … t0-0.5 (x, y: 12; t0 itself is always the origin), and with ego status also the
    7 past speeds and speed, forward/left acceleration, yaw rate at t0 (11 more).

    Returns:
        [N, 12] or [N, 23] float32.
    """
    hx = D.list_column(clips, "hist_x", 7, where)[:, :6]
    hy = D.list_column(clips, "hist_y", 7, where)[:, :6]
    parts = [hx, hy]
    if use_ego_status:
        parts.append(D.list_column(clips, "hist_speed", 7, where))
        parts.append(clips[["speed_mps", "accel_forward", "accel_left", "yaw_rate"]].to_numpy(np.float64))
    X = np.concatenate(parts, 1)
    if not np.isfinite(X).all():
        row = int(np.where(~np.isfinite(X).all(1))[0][0])
        raise StageInputError(f"{where}: non-finite history or ego status at clip {clips['clip_id'].iloc[row]!r}")
    return X.astype(np.float32)


class EgoMLP(nn.Module):
    """AD-MLP-style planner: standardised features → hidden ReLU blocks → 12 standardised outputs (6 × (x, y))."""

    def __init__(self, in_dim: int, hidden_dim: int, n_hidden_layers: int):
        super().__init__()
        layers: list[nn.Module] = []
        d = in_dim
        for _ in range(n_hidden_layers):
            layers += [nn.Linear(d, hidden_dim), nn.ReLU()]
            d = hidden_dim
        layers.append(nn.Linear(d, 12))
        self.net = nn.Sequential(*layers)
        self.register_buffer("x_mean", torch.zeros(in_dim))
        self.register_buffer("x_std", torch.ones(in_dim))
        self.register_buffer("y_mean", torch.zeros(12))
        self.register_buffer("y_std", torch.ones(12))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, F) raw features → (B, 6, 2) waypoints in metres."""
        z = self.net((x - self.x_mean) / self.x_std)  # (B, 12)
        return (z * self.y_std + self.y_mean).view(-1, 6, 2)


@dataclass
class MLPFit:
    """A trained MLP baseline and what its training measured."""

    model: EgoMLP
    losses: list[float]  # mean L1 (m) per epoch
    n_train: int
    train_s: float


def train_mlp(X: np.ndarray, Y: np.ndarray, mask: np.ndarray, cfg: EgoMLPConfig) -> MLPFit:
    """Fit an ``EgoMLP`` with an L1 loss on the valid future steps (seeded, CPU).

    Args:
        X: [N, F] features. Y: [N, 6, 2] GT waypoints. mask: [N, 6] bool GT-valid.
        cfg: size and optimisation.
    """
    if len(X) == 0:
        raise StageInputError(f"clips/{cfg.train_subset}.parquet: no clips to train the MLP baseline on")
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    model = EgoMLP(X.shape[1], cfg.hidden_dim, cfg.n_hidden_layers)
    x = torch.as_tensor(X, dtype=torch.float32)
    y = torch.as_tensor(np.nan_to_num(Y), dtype=torch.float32)  # (N, 6, 2)
    m = torch.as_tensor(mask, dtype=torch.float32)[..., None]  # (N, 6, 1)
    yf = y.view(len(y), 12)
    model.x_mean.copy_(x.mean(0))
    model.x_std.copy_(x.std(0, unbiased=False).clamp_min(1e-3))
    model.y_mean.copy_(yf.mean(0))
    model.y_std.copy_(yf.std(0, unbiased=False).clamp_min(1e-3))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    losses = []
    t0 = time.perf_counter()
    for _ in range(cfg.epochs):
        perm = torch.randperm(len(x), generator=gen)
        total, count = 0.0, 0.0
        for s in range(0, len(x), cfg.batch_size):
            idx = perm[s : s + cfg.batch_size]
            pred = model(x[idx])
            err = ((pred - y[idx]).abs() * m[idx]).sum()
            n = m[idx].sum().clamp_min(1.0) * 2
            loss = err / n
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += err.item()
            count += n.item()
        losses.append(total / max(count, 1.0))
    return MLPFit(model.eval(), losses, len(x), time.perf_counter() - t0)


def predict_mlp(model: EgoMLP, X: np.ndarray) -> np.ndarray:
    """[N, F] features → [N, 6, 2] waypoints."""
    with torch.no_grad():
        return model(torch.as_tensor(X, dtype=torch.float32)).double().numpy()


def save_mlp(model: EgoMLP, path, cfg: EgoMLPConfig, use_ego_status: bool) -> None:
    """Save weights and normalisers as safetensors (config in the metadata)."""
    meta = {"config": cfg.model_dump_json(), "use_ego_status": json.dumps(use_ego_status),
            "in_dim": str(model.x_mean.numel())}
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path), metadata=meta)


def load_mlp(path) -> tuple[EgoMLP, bool]:
    """Rebuild an ``EgoMLP`` saved by ``save_mlp``; returns (model, use_ego_status)."""
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
    cfg = EgoMLPConfig.model_validate_json(meta["config"])
    model = EgoMLP(int(meta["in_dim"]), cfg.hidden_dim, cfg.n_hidden_layers)
    model.load_state_dict(load_file(str(path)))
    return model.eval(), json.loads(meta["use_ego_status"])


# -------------------------------------------------------------------------------------------- the stage


def _retrieval_arrays(ctx: StageContext, subset: str, clip_ids: list[str]) -> tuple[np.ndarray, np.ndarray]:
    view = ctx.parent("retrieve")
    where = f"retrieve/{view.key}/{subset}.parquet"
    df = D.read_table(view, f"{subset}.parquet", D.RETRIEVE_COLUMNS).set_index("clip_id")
    missing = [c for c in clip_ids if c not in df.index]
    if missing:
        raise StageInputError(f"{where}: no neighbours for {len(missing)} clips, e.g. {missing[0]!r}")
    df = df.loc[clip_ids]
    out = []
    for col in ("neighbor_fut_x", "neighbor_fut_y"):
        rows = []
        for cid, v in zip(clip_ids, df[col]):
            a = np.asarray([np.asarray(r, np.float64) for r in v]) if v is not None and len(v) else np.zeros((0, 6))
            if a.ndim != 2 or a.shape[1] != 6 or len(a) == 0:
                raise StageInputError(f"{where}: field {col!r} of clip {cid!r} must be [K >= 1][6], got {a.shape}")
            rows.append(a)
        k = min(len(r) for r in rows)
        out.append(np.stack([r[:k] for r in rows]))
    return out[0], out[1]


def run_baselines_stage(ctx: StageContext) -> dict:
    """Predict every configured baseline for the configured subsets.

    Reads ``clips/{subset}.parquet`` (and ``clips/{mlp.train_subset}.parquet`` for the MLPs) and
    ``retrieve/{subset}.parquet``. Writes ``predictions/<method>.parquet`` (clip_id, subset, pred_x, pred_y),
    ``mlp/<method>.safetensors``, ``mlp/curves.parquet`` and ``baselines.json``.

    Returns:
        summary: methods, clip counts per subset, MLP training loss and time, retrieval K.
    """
    cfg: BaselinesConfig = ctx.config  # type: ignore[assignment]
    clips_view = ctx.parent("clips")
    subsets = {s: D.load_clips(clips_view, s) for s in cfg.subsets}
    summary: dict = {"methods": list(cfg.methods), "n_clips": {s: len(df) for s, df in subsets.items()},
                     "uses_ego_status": {m: USES_EGO_STATUS[m] for m in cfg.methods},
                     "input_protocol": {m: BASELINE_INPUTS[m] for m in cfg.methods}}
    preds: dict[str, dict[str, np.ndarray]] = {m: {} for m in cfg.methods}

    mlp_methods = [m for m in cfg.methods if m in ("ego_mlp", "traj_mlp")]
    if mlp_methods:
        train = D.load_clips(clips_view, cfg.mlp.train_subset)
        where = f"clips/{clips_view.key}/{cfg.mlp.train_subset}.parquet"
        Y, mask = D.gt_arrays(train, where)
        curves = []
        (ctx.out_dir / "mlp").mkdir(parents=True, exist_ok=True)
        for method in mlp_methods:
            ego = method == "ego_mlp"
            fit = train_mlp(mlp_features(train, ego, where), Y, mask, cfg.mlp)
            save_mlp(fit.model, ctx.out_dir / "mlp" / f"{method}.safetensors", cfg.mlp, ego)
            curves += [{"method": method, "epoch": i + 1, "train_l1_m": v} for i, v in enumerate(fit.losses)]
            summary[f"{method}_train_l1_m"] = fit.losses[-1]
            summary[f"{method}_train_s"] = round(fit.train_s, 3)
            summary[f"{method}_n_train"] = fit.n_train
            for s, df in subsets.items():
                preds[method][s] = predict_mlp(fit.model, mlp_features(df, ego, f"clips/{s}.parquet"))
        pd.DataFrame(curves).to_parquet(ctx.out_dir / "mlp" / "curves.parquet", index=False)

    for s, df in ctx.progress(list(subsets.items()), desc="baselines"):
        n = len(df)
        speed = df["speed_mps"].to_numpy(np.float64)
        if "stay_still" in preds:
            preds["stay_still"][s] = stay_still(n)
        if "constant_velocity_current_speed" in preds:
            preds["constant_velocity_current_speed"][s] = constant_velocity_current_speed(speed)
        if "constant_velocity_last_displacement" in preds:
            where = f"clips/{clips_view.key}/{s}.parquet"
            preds["constant_velocity_last_displacement"][s] = constant_velocity_last_displacement(
                D.list_column(df, "hist_x", 7, where), D.list_column(df, "hist_y", 7, where))
        if "constant_velocity_yaw_rate" in preds:
            preds["constant_velocity_yaw_rate"][s] = constant_velocity_yaw_rate(
                speed, df["yaw_rate"].to_numpy(np.float64), cfg.yaw_rate_eps)
        if {"retrieval_top1", "retrieval_mean_topk"} & set(preds):
            nx, ny = _retrieval_arrays(ctx, s, df["clip_id"].tolist())
            summary.setdefault("retrieval_k_available", {})[s] = int(nx.shape[1])
            if "retrieval_top1" in preds:
                preds["retrieval_top1"][s] = retrieval_mean(nx, ny, 1)
            if "retrieval_mean_topk" in preds:
                k = nx.shape[1] if cfg.retrieval_mean_k is None else min(cfg.retrieval_mean_k, nx.shape[1])
                summary.setdefault("retrieval_mean_k", {})[s] = int(k)
                preds["retrieval_mean_topk"][s] = retrieval_mean(nx, ny, k)

    (ctx.out_dir / "predictions").mkdir(parents=True, exist_ok=True)
    for method, by_subset in preds.items():
        frames = []
        for s, p in by_subset.items():
            frames.append(pd.DataFrame({
                "clip_id": subsets[s]["clip_id"].to_numpy(),
                "subset": s,
                "pred_x": [row.tolist() for row in p[..., 0]],
                "pred_y": [row.tolist() for row in p[..., 1]],
            }))
        pd.concat(frames, ignore_index=True).to_parquet(ctx.out_dir / "predictions" / f"{method}.parquet", index=False)
    ctx.write_json("baselines.json", {"methods": list(cfg.methods), "uses_ego_status": summary["uses_ego_status"],
                                      "input_protocol": summary["input_protocol"]})
    return summary
