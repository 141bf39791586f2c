"""What training does for each shipped DML model: recall on images it was trained on against held-out ones.

If a model retrieved well on its training images and badly on new ones, it would have
over-fitted (more data, more augmentation). If it retrieves as badly on its training images
as on held-out ones, it under-fits: the training did not find location-specific features at
all (more capacity, more steps, pretrained weights). Each shipped model is compared with
its untrained start where it has one, and both with random retrieval, on the demo preset's
concrete texture: R_0@11 of the training sequence ``train_a``, of the held-out ``test`` sequence,
and of every reference against the other references. The shipped default (the cnn family, one
network for every floor, compact) is measured as it is; the NetVLAD model
(``dml_netvlad_demo.pt``) also from its start, k-means centroids of the references with the
least-squares scale (``groundret.training.netvlad.initial_head``).
"""
from __future__ import annotations

import hashlib

import numpy as np

from .common import Row, bench_dataset

SECTION = "dml"
K = 11


def _recall(overlap, idx: np.ndarray) -> float:
    from groundret.metrics import score_texture

    return float(score_texture(overlap, idx, K)["recall"]["0"])


def run(quick: bool = False) -> list[Row]:
    from groundret.data.dataset import load_dataset
    from groundret.models.checkpoint import LoadedModel, load_model
    from groundret.models.netvlad import NetVladModel
    from groundret.retrieval.embed import embed_texture
    from groundret.training.netvlad import initial_head, training_data
    from groundret.nn.index import build_index
    from groundret.retrieval.methods.dml import default_model
    from groundret.geometry.overlap import overlap_matrix

    def weights_digest(state: dict) -> str:
        # The embedding cache is keyed by the weights themselves.
        return hashlib.sha256(b"".join(t.detach().numpy().tobytes() for t in state.values())).hexdigest()

    data = bench_dataset("demo", "concrete")
    tex = load_dataset(data).textures["concrete"]
    nv = load_model(default_model().parent / "dml_netvlad_demo.pt")
    start = NetVladModel({"concrete": initial_head(training_data(tex, nv.model.conf), nv.model.conf)},
                                 nv.model.conf)
    models = {"the default model (cnn family, every floor; whole-image embedding)": load_model(default_model()),
              "netvlad model": nv,
              "netvlad, untrained (k-means start)": LoadedModel(start, dict(nv.config), nv.path, weights_digest(start.state_dict()))}
    refs_overlap = overlap_matrix(tex.database.poses, tex.database.poses, tex.image_size).tolil()
    refs_overlap.setdiag(0)
    refs_overlap = refs_overlap.tocsr()
    refs_overlap.eliminate_zeros()
    sets = {name: (tex.sequences[name], overlap_matrix(tex.sequences[name].poses, tex.database.poses, tex.image_size))
            for name in ("train_a", "test")}
    rows: list[Row] = []
    rng = np.random.default_rng(0)
    n = len(tex.database)
    for name, (seq, ov) in sets.items():
        idx = np.stack([rng.choice(n, K, replace=False) for _ in range(len(seq))])
        rows.append(Row(SECTION, f"random retrieval: R_0@{K} of {name}", _recall(ov, idx), "",
                        f"{len(seq)} queries, {n} references"))
    for label, model in models.items():
        refs = embed_texture(tex, tex.database.paths, model)
        index = build_index("brute", refs)
        for name, (seq, ov) in sets.items():
            _, idx = index.search(embed_texture(tex, seq.paths, model), K)
            seen = "seen in training" if name.startswith("train") else "held out"
            rows.append(Row(SECTION, f"{label}: R_0@{K} of {name} ({seen})", _recall(ov, idx), "",
                            f"{len(seq)} queries"))
        _, idx = index.search(refs, K + 1)
        rows.append(Row(SECTION, f"{label}: R_0@{K} of each reference among the others", _recall(refs_overlap, idx[:, 1:]), "",
                        "the references are training images too; the nearest (itself) left out"))
    return rows
