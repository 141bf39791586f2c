"""What a training run leaves beside its checkpoint: the training curve (PNG) and the model card (JSON)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from groundret.io import atomic_path, atomic_write_json


def write_curve(history: dict, png: Path, title: str = "") -> Path:
    """Training loss and validation recall against steps -> PNG (atomic)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    loss = np.array(history.get("loss", []), dtype=float).reshape(-1, 2)
    if len(loss):
        ax.plot(loss[:, 0], loss[:, 1], color="0.8", lw=0.6)
        win = max(1, min(50, len(loss) // 10))
        smooth = np.convolve(loss[:, 1], np.ones(win) / win, mode="valid")
        ax.plot(loss[win - 1:, 0], smooth, color="tab:gray", lw=1.2, label=f"training loss ({win}-step mean)")
    ax.set_xlabel("step")
    ax.set_ylabel("overlap loss")
    ax.set_yscale("log")
    ax2 = ax.twinx()
    val = history.get("val", [])
    if val:
        steps = [v["step"] for v in val]
        ks = sorted({v["k"] for v in val})
        ktxt = f"k={ks[0]}" if len(ks) == 1 else "k per texture"
        ax2.plot(steps, [v["R0"] for v in val], "o-", color="tab:blue", label=f"val R_0@{ktxt}")
        ax2.plot(steps, [v["R20"] for v in val], "s-", color="tab:orange", label=f"val R_20@{ktxt}")
    ax2.set_ylim(0, 1)
    ax2.set_ylabel("validation recall")
    lines = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    labels = ax.get_legend_handles_labels()[1] + ax2.get_legend_handles_labels()[1]
    ax.legend(lines, labels, loc="center right", fontsize=8)
    ax.set_title(title or "DML training", fontsize=10)
    return _save_figure(fig, png)



def write_card(path: Path, ckpt: Path, conf: dict, history: dict, seconds: float, step: int, data: Path,
               command: str | None = None) -> Path:
    """The model card: command (``command``, the command line that trained it; "" if none), time,
    data, configuration and last validation recall."""
    last = history["val"][-1] if history.get("val") else None
    card = {"checkpoint": ckpt.name, "command": command or "",
            "training_minutes": round(seconds / 60.0, 2), "steps": step,
            # allpairs batches are images (every same-texture pair of them supervised); pairs batches are pairs
            ("images_seen" if conf.get("loss") == "allpairs" else "pairs_seen"): step * conf["batch_size"],
            "data": {"folder": str(data), "textures": history.get("textures"), "training_pairs": history.get("pairs")},
            "config": conf, "validation": last,
            # the weights in the checkpoint: the best validated step (training keeps it), with its recall
            "kept": history.get("kept"), "validation_start": history["val"][0] if history.get("val") else None,
            "size_bytes": ckpt.stat().st_size if ckpt.exists() else None}
    return atomic_write_json(path, card)



def write_texture_curves(histories: dict, png: Path, title: str = "") -> Path:
    """Per-texture training curves of a per-texture family -> PNG (atomic).

    Top: training loss (moving mean) per texture; bottom: validation R_0@k per texture, the
    kept (best validated) step starred. ``histories``: texture -> {"loss": [[step, loss, ...]],
    "val": [{"step", "R0", "k"}], "kept": {"step", "R0"}}.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(7, 6), dpi=110, sharex=True)
    for i, (key, h) in enumerate(histories.items()):
        color = f"C{i % 10}"
        # a model for every floor has one history, its validation the mean over its floors
        name = f"{len(h['floors'])} floors, mean" if h.get("floors") else key
        loss = np.array([row[:2] for row in h.get("loss", [])], dtype=float).reshape(-1, 2)
        loss = loss[np.isfinite(loss[:, 1])]  # steps without a loss (no corresponding points) are left out
        if len(loss):
            win = max(1, min(20, len(loss) // 5))
            smooth = np.convolve(loss[:, 1], np.ones(win) / win, mode="valid")
            ax.plot(loss[win - 1:, 0], smooth, color=color, lw=1.2, label=name)
        if h.get("warmup_steps") and h["warmup_steps"] < h.get("steps", math.inf):
            # the InfoNCE warm-up ends there and a joint phase follows: its loss is on another scale
            ax.axvline(h["warmup_steps"], color=color, lw=0.8, ls="--")
        val = h.get("val", [])
        if val:
            k = val[0].get("k")
            ax2.plot([v["step"] for v in val], [v["R0"] for v in val], "o-", ms=3, color=color, lw=1,
                     label=f"{name} (k={k})" if k is not None and k > 0 else f"{name} (each floor's k)")
        kept = h.get("kept")
        if kept and kept.get("step") is not None:
            ax2.plot([kept["step"]], [kept["R0"]], "*", ms=12, color=color, mec="k")
    ax.set_ylabel("training loss: InfoNCE\n(after a dashed line, the joint\nphase: overlap + weighted InfoNCE)", fontsize=8)
    ax.set_yscale("log")
    ax.legend(fontsize=7, ncol=3)
    ax2.set_ylabel("held-out R_0@k (star: kept)")
    ax2.set_xlabel("step" if any(h.get("floors") for h in histories.values()) else "step (per texture)")
    ax2.set_ylim(0, 1)
    ax2.legend(fontsize=7, ncol=3)
    ax.set_title(title or "cnn training", fontsize=10)
    return _save_figure(fig, png)


def _save_figure(fig, png: Path) -> Path:
    """Lay out, write atomically as PNG and close a matplotlib figure."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic_path(png) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return png
