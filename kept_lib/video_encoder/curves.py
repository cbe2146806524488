"""The encoder's training curves: one row of ``curves.parquet`` per epoch, and their plot ``curves.png``.

Columns, in the contract's order (docs/contracts.md, "encoder"): epoch, step, train_loss, val_loss, the mean
positive and hard-negative cosine similarities pos_sim, hard_neg_sim (equal values flag a collapsed
embedding), val_retrieval_ade, val_eff_rank, lr_encoder (the encoder group's rate at the epoch's last step).
Epoch 0 is the untrained encoder: its training entries are NaN.
"""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd


def curve_row(epoch: int, step: int, val: dict[str, float], *, train_loss: float = math.nan,
              pos_sim: float = math.nan, hard_neg_sim: float = math.nan, lr_encoder: float = math.nan) -> dict:
    """One row of curves.parquet, columns in the contract's order; ``val``: the epoch's validation metrics
    (NaN training entries: epoch 0, the untrained encoder)."""
    return {"epoch": epoch, "step": step, "train_loss": train_loss, "val_loss": val["val_loss"], "pos_sim": pos_sim,
            "hard_neg_sim": hard_neg_sim, "val_retrieval_ade": val["val_retrieval_ade"],
            "val_eff_rank": val["val_eff_rank"], "lr_encoder": lr_encoder}


def render_curves(curves: pd.DataFrame, path: Path) -> None:
    """Plot train and validation loss, and the validation retrieval metric, against epoch to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(9, 3.2), dpi=100)
    ax.plot(curves["epoch"], curves["train_loss"], "o-", label="train")
    ax.plot(curves["epoch"], curves["val_loss"], "s-", label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("hard-negative InfoNCE")
    ax.set_title("TFSF encoder")
    ax.grid(alpha=0.3)
    ax.legend()
    if "val_retrieval_ade" in curves:
        ax2.plot(curves["epoch"], curves["val_retrieval_ade"], "d-", color="C2")
    ax2.set_xlabel("epoch")
    ax2.set_ylabel("future L2 of nearest database clip (m)")
    ax2.set_title("validation retrieval (lower is better)")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
