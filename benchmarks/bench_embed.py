"""Embedding throughput against the bare model forward; training pairs/s against bare forward + backward.

Uses ``groundret.retrieval.embed.throughput_report`` (the DML engineer's hook): the same batch, the
same model, measured side by side (best of N). "Bare" runs the model on a ready float
tensor; the pipeline starts from the uint8 image store (conversion, and for training the
pair gathering, augmentation and overlap recomputation, included).
"""
from __future__ import annotations

from groundret.retrieval.embed import throughput_report

from .common import Row

SECTION = "embed"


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
