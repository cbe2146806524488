"""The loss curves of a LoRA run on disk: ``curves.parquet`` and ``curves.png``."""

from __future__ import annotations

from pathlib import Path


def save_curves(curves: list[dict[str, float]], out_dir: Path, title: str = "") -> dict[str, Path]:
    """Write ``curves.parquet`` (step, epoch, lr, train_loss, val_loss) and ``curves.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    out_dir.mkdir(parents=True, exist_ok=True)
    df = pd.DataFrame(curves, columns=["step", "epoch", "lr", "train_loss", "val_loss"])
    df = df.astype({"step": "int64", "epoch": "float64", "lr": "float64", "train_loss": "float64", "val_loss": "float64"})
    pq = out_dir / "curves.parquet"
    df.to_parquet(pq, index=False)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    tr = df.dropna(subset=["train_loss"])
    va = df.dropna(subset=["val_loss"])
    ax.plot(tr["step"], tr["train_loss"], label="train", lw=1)
    if len(va):
        ax.plot(va["step"], va["val_loss"], "o-", label="val", ms=3)
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("answer-token cross-entropy")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    png = out_dir / "curves.png"
    fig.savefig(png, dpi=100)
    plt.close(fig)
    return {"parquet": pq, "png": png}


__all__ = ["save_curves"]
