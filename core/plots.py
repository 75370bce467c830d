"""Training curves from a ``log.jsonl`` (matplotlib, headless Agg backend)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from datagen.dataset import atomic_write_bytes


def read_log(path: str | os.PathLike[str]) -> list[dict]:
    """The records of a JSONL training log (blank lines skipped)."""
    path = Path(path)
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def training_curve(
    log_path: str | os.PathLike[str], png_path: str | os.PathLike[str], val_metric: str = "iou"
) -> bool:
    """Plot loss (log scale when positive) and ``val_<val_metric>`` against iteration.

    Writes ``png_path`` atomically; returns False (and writes nothing) when the log is empty.
    """
    records = read_log(log_path)
    if not records:
        return False
    import io

    import matplotlib

    matplotlib.use("Agg")  # headless: no display on training machines
    from matplotlib.figure import Figure

    its = [r["iteration"] for r in records if "loss" in r]
    losses = [r["loss"] for r in records if "loss" in r]
    key = f"val_{val_metric}"
    val = [(r["iteration"], r[key]) for r in records if key in r]
    fig = Figure(figsize=(6.4, 3.6), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(its, losses, color="tab:blue", lw=1.2, label="train loss")
    if losses and min(losses) > 0:
        ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("train loss", color="tab:blue")
    ax.grid(alpha=0.3)
    if val:
        ax2 = ax.twinx()
        ax2.plot(
            [v[0] for v in val], [v[1] for v in val], "o-", color="tab:orange", ms=3, label=key
        )
        ax2.set_ylabel(key, color="tab:orange")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(png_path, buf.getvalue())
    return True
