"""Embedding throughput against the bare model forward; training pairs/s against bare forward + backward.

``throughput_report`` measures the same batch with the same model, side by side (best of N). "Bare" runs the model on a ready float
tensor; the pipeline starts from the uint8 image store (conversion, and for training the
pair gathering, augmentation and overlap recomputation, included).
"""
from __future__ import annotations

import time

import numpy as np

from .common import Row

SECTION = "embed"


def throughput_report(backbone: str = "smallcnn", batch_size: int = 64, input_size: tuple[int, int] | None = None,
                      repeats: int = 5, threads: int | None = None, seed: int = 0) -> dict:
    """Measure the data path against the bare model, side by side on the same batch.

    * embedding: ``model(x)`` on a ready float tensor vs ``embed_pixels`` from uint8 images;
    * training: forward + loss + backward + Adam step on ready tensors vs ``groundret.training.cnn.train_step``
      (gathering pairs from the uint8 store, augmentation, overlap recomputation included).

    Bare and pipeline runs alternate, ``repeats`` rounds. Returns seconds per batch (best of
    each), the ratio of the bests and the median of the per-round ratios (robust on a shared CPU).
    """
    import torch

    from groundret.models.backbones import build_model, get_spec
    from groundret.retrieval.embed import embed_pixels
    from groundret.training.augment import Augment, draw_augment, make_batch
    from groundret.training.cnn import train_step
    from groundret.training.losses import overlap_loss
    from groundret.training.pair_table import PairTable

    if threads:
        torch.set_num_threads(threads)
    w, h = input_size or get_spec(backbone).input_size
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    model = build_model(backbone)
    pixels = rng.integers(0, 256, (2 * batch_size, h, w), dtype=np.uint8)

    def paired(bare, pipeline) -> tuple[float, float, float]:
        """Interleaved runs (the machine may be shared): best of each and the median per-round ratio."""
        bare(), pipeline()  # warm-up
        tb, tp = [], []
        for _ in range(repeats):
            for fn, acc in ((bare, tb), (pipeline, tp)):
                t0 = time.perf_counter()
                fn()
                acc.append(time.perf_counter() - t0)
        return min(tb), min(tp), float(np.median(np.array(tp) / np.array(tb)))

    x = torch.from_numpy(pixels[:batch_size]).unsqueeze(1).float() / 255.0
    model.eval()

    def bare_forward() -> None:
        with torch.inference_mode():
            model(x)

    t_fwd, t_embed, r_embed = paired(bare_forward, lambda: embed_pixels(model, pixels[:batch_size], batch_size))

    # Training: a synthetic pair table over the same pixels (poses: identity, full overlap).
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, weight_decay=1e-5)
    xq = torch.from_numpy(pixels[:batch_size]).unsqueeze(1).float() / 255.0
    xr = torch.from_numpy(pixels[batch_size:]).unsqueeze(1).float() / 255.0
    target = torch.full((batch_size,), 0.5)

    def bare_train() -> None:
        opt.zero_grad(set_to_none=True)
        e = model(torch.cat([xq, xr]))
        overlap_loss(e[:batch_size], e[batch_size:], target).backward()
        opt.step()

    eye = np.repeat(np.eye(3)[None], 2 * batch_size, axis=0)
    eye[:, 0, 2] = np.arange(2 * batch_size) * 10.0  # distinct, partly overlapping footprints
    table = PairTable(q_rows=np.arange(batch_size), r_rows=np.arange(batch_size, 2 * batch_size),
                      overlap=np.full(batch_size, 0.5), q_pose=eye[:batch_size], r_pose=eye[batch_size:],
                      image_wh=np.tile(np.array([[float(w * 5), float(h * 5)]]), (batch_size, 1)))
    aug = Augment()
    store = torch.from_numpy(pixels)
    ids = np.arange(batch_size)
    def pipeline_train() -> None:
        params = draw_augment(aug, np.random.default_rng(0), batch_size)
        train_step(model, opt, *make_batch(store, table, ids, params))

    t_bare_train, t_train, r_train = paired(bare_train, pipeline_train)
    return {"backbone": backbone, "batch_size": batch_size, "input_size": [w, h], "threads": torch.get_num_threads(),
            "forward_s": t_fwd, "embed_s": t_embed, "embed_ratio": t_embed / t_fwd, "embed_ratio_median": r_embed,
            "forward_backward_s": t_bare_train, "train_step_s": t_train, "train_ratio": t_train / t_bare_train,
            "train_ratio_median": r_train}


def rows_for(rep: dict) -> list[Row]:
    tag = f"{rep['backbone']} {rep['input_size'][0]}x{rep['input_size'][1]}, batch {rep['batch_size']}, {rep['threads']} threads"
    b = rep["batch_size"]
    e_ok = rep["embed_ratio"] <= 1.10
    t_ok = rep["train_ratio"] <= 1.20
    return [
        Row(SECTION, f"{tag}: bare forward", b / rep["forward_s"], "images/s"),
        Row(SECTION, f"{tag}: embed_pixels (uint8 store -> embeddings)", b / rep["embed_s"], "images/s"),
        Row(SECTION, f"{tag}: TARGET embedding / bare forward time", rep["embed_ratio"], "x",
            ("MET" if e_ok else "NOT MET") + " (target <= 1.10)"),
        Row(SECTION, f"{tag}: bare forward + backward + Adam step", b / rep["forward_backward_s"], "pairs/s"),
        Row(SECTION, f"{tag}: train_step (gather, augment, overlap, step)", b / rep["train_step_s"], "pairs/s"),
        Row(SECTION, f"{tag}: TARGET training / bare forward+backward time", rep["train_ratio"], "x",
            ("MET" if t_ok else "NOT MET") + " (target <= 1.20)"),
    ]


def run(quick: bool = False) -> list[Row]:
    rows = rows_for(throughput_report("smallcnn", batch_size=16 if quick else 64, repeats=2 if quick else 5))
    if not quick:
        rows += rows_for(throughput_report("resnet18", batch_size=32, repeats=3))
    return rows
