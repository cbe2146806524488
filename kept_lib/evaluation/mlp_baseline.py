"""The AD-MLP-style baselines ``ego_mlp`` (with ego status) and ``traj_mlp`` (past trajectory only):
features, model, seeded CPU training with an L1 loss, prediction, safetensors save / load."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch
from safetensors.torch import load_file
from torch import nn

from kept_lib.evaluation import data as D
from kept_lib.evaluation.config import EgoMLPConfig
from kept_lib.engine.stage_api import StageInputError
from kept_lib.training.checkpoints import save_safetensors

MLP_METHODS = ("ego_mlp", "traj_mlp")  # the baselines this module trains; ego_mlp reads the ego status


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
    save_safetensors({k: v.contiguous() for k, v in model.state_dict().items()}, path, metadata=meta)


def load_mlp(path) -> tuple[EgoMLP, bool]:
    """Rebuild an ``EgoMLP`` saved by ``save_mlp``; returns (model, use_ego_status)."""
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
    cfg = EgoMLPConfig.model_validate_json(meta["config"])
    model = EgoMLP(int(meta["in_dim"]), cfg.hidden_dim, cfg.n_hidden_layers)
    model.load_state_dict(load_file(str(path)))
    return model.eval(), json.loads(meta["use_ego_status"])
