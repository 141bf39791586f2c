"""Deep metric learning retrieval: embed references and queries, k nearest by L2 distance.

The default model is the shipped one, ``assets/models/dml_general_compact.pt``: the cnn family,
one network for every floor (trained on the procedural floors at several seeds and
resolutions and on the real-photo check set; its card lists them), with region vectors
projected and product-quantised to 8,000 bytes a reference by ``groundret project``. It embeds
any floor, whatever its name. It is found at ``Path(__file__).resolve().parents[3] /
"assets/models/"``: the repository root of a source checkout or an editable install (``pip
install -e .``). A wheel install does not carry ``assets/``; pass ``--model`` there.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from groundret.data.dataset import ImageSequence, Texture
from groundret.errors import InputError

DEFAULT_INDEX = "brute"
DEFAULT_MODEL = "dml_general_compact.pt"  # in assets/models/; its card: dml_general_compact.json


@dataclass(frozen=True)
class Options:
    model: Path | None = None  # None: the shipped default_model()
    index: str = DEFAULT_INDEX
    batch_size: int = 256
    regions: int | None = None  # the cnn family's region scale; None: the model's own (DenseConf.regions)


def default_model() -> Path:
    return Path(__file__).resolve().parents[3] / "assets" / "models" / DEFAULT_MODEL


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", type=Path, default=None,
                        help=f"DML checkpoint (default: the shipped assets/models/{DEFAULT_MODEL}, the cnn family, one "
                             "network for every floor, region vectors in 8,000 bytes a reference)")
    parser.add_argument("--index", choices=["kdtree", "brute", "brute-bf16", "faiss", "faiss-hnsw"], default=DEFAULT_INDEX,
                        help="nearest-neighbour index (exact: kdtree = brute = brute-bf16 = faiss; faiss-hnsw "
                             "approximate; default brute; brute-bf16 is fastest for big maps on CPUs with bfloat16 units)")
    parser.add_argument("--batch-size", type=int, default=Options.batch_size, help="images per forward pass when embedding (default 256)")
    parser.add_argument("--regions", type=int, default=None, metavar="N",
                        help="cnn-family models: besides the whole image, embed every image over windows of 1/N of its "
                             "side at a stride of 1/(2N) and rank references by their best pair of vectors "
                             "(default: the model's own, 4 for models trained since the option; 0: the whole image only)")


def _model_path(options: Options) -> Path:
    path = options.model
    if path is None:
        path = default_model()
        if not path.is_file():
            raise InputError(path, "the shipped default model is missing (source checkout or editable install needed); pass --model CKPT")
    return Path(path)


def describe(options: Options) -> dict:
    from groundret.cache import file_digest

    path = _model_path(options)
    out = {"model": str(path), "model_sha256": file_digest(path) if path.is_file() else None,
           "index": options.index}
    if options.regions is not None:
        out["regions"] = int(options.regions)
    if path.is_file():
        from groundret.retrieval.methods.dml_compact import describe_projection

        out.update(describe_projection(path))
    return out


def retrieve_texture(texture: Texture, sequences: list[ImageSequence], k: int, options: Options) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    from groundret.models.checkpoint import load_model
    from groundret.retrieval.embed import embed_texture
    from groundret.nn.index import build_index

    batch = int(options.batch_size or 256)
    if batch <= 0:
        raise InputError(None, f"--batch-size must be positive, got {batch}")
    loaded = load_model(_model_path(options))
    scale = 0
    if hasattr(loaded.model, "for_texture"):  # the cnn family (groundret.models.dense_cnn)
        from groundret.retrieval.methods.dml_regions import region_scale

        scale = region_scale(loaded, options.regions)
        if scale < 0:
            raise InputError(None, f"--regions must not be negative, got {scale}")
        loaded = loaded.for_texture(texture)
    elif options.regions is not None:
        raise InputError(loaded.path, "--regions applies to cnn-family models (groundret train --backbone cnn) only")
    index_name = options.index
    if scale > 1:
        from groundret.retrieval.methods.dml_regions import retrieve_regions

        return retrieve_regions(texture, sequences, k, loaded, index_name, batch, scale)
    if loaded.projection is not None:  # a compact-embedding model (groundret project)
        from groundret.retrieval.methods.dml_compact import retrieve_projected

        return retrieve_projected(texture, sequences, k, loaded, index_name, batch)
    if loaded.on_local_features:
        return _retrieve_netvlad(texture, sequences, k, loaded, index_name, batch)
    refs = embed_texture(texture, texture.database.paths, loaded, batch)
    index = build_index(index_name, refs)
    out = {}
    for seq in sequences:
        queries = embed_texture(texture, seq.paths, loaded, batch)
        dist, idx = index.search(queries, k)
        out[seq.name] = (dist.astype(np.float64), idx.astype(np.int64))
    return out


def _retrieve_netvlad(texture: Texture, sequences: list[ImageSequence], k: int, loaded, index_name: str,
                      batch: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """NetVLAD: every reference as V vectors (sharp + blurred variants, with their penalties);
    the first k distinct references of the V k nearest vectors (``groundret.models.netvlad``)."""
    from groundret.retrieval.embed import embed_texture
    from groundret.nn.index import build_index
    from groundret.models.netvlad import augmented_references, query_vectors
    from groundret.ranking import first_distinct

    head = loaded.model.head(texture.name, loaded.path)
    conf = loaded.model.conf
    variants = [embed_texture(texture, texture.database.paths, loaded, batch)]
    variants += [embed_texture(texture, texture.database.paths, loaded, batch, blur_sigma=s) for s in conf.reference_blur]
    refs, owner = augmented_references(variants, head.variant_penalty.numpy())
    index = build_index(index_name, refs)
    wide = min(len(refs), conf.variants * k)
    out = {}
    for seq in sequences:
        queries = query_vectors(embed_texture(texture, seq.paths, loaded, batch))
        dist, idx = index.search(queries, wide)
        refs_i, refs_d = first_distinct(owner, idx, dist, k)
        out[seq.name] = (refs_d, refs_i)
    return out
