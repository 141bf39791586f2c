"""Stage: fit a compact-embedding projection for a DML checkpoint -> a new checkpoint.

``groundret project MODEL DATA --dims 4096 --out MODEL_OUT [--float16 | --pq M]``: for every texture
of DATA (NetVLAD: each texture's head; the cnn family: each texture's network; an image CNN:
one projection shared by all textures), the
embeddings of its training-sequence images (minus the held-out validation tail) and of its
references (every reference variant) are the fit set of a PCA-whitening
(``groundret.models.compact``); a cnn-family model with region vectors (``DenseConf.regions``)
is fitted instead on every region vector (whole image and windows) of those references and
training images, since every one of them is projected and searched, streamed into their mean
and covariance (``compact.MomentAccumulator``) so the fit set is never held.
NetVLAD's variant penalties are refitted in the projected
space on the same training images (``groundret.training.netvlad.fit_variant_penalties``). The
held-out tail measures R_0@k of the full and of the projected embedding (the model's
validation k), printed and kept in the checkpoint's ``projection_config``. MODEL_OUT is MODEL
with the projection block added: the weights are unchanged, so a full-embedding loader still
reads them, and ``groundret retrieve --method dml --model MODEL_OUT`` uses the projection.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from groundret.data.dataset import Texture, load_dataset, parse_name_list
from groundret.errors import InputError
from groundret.models.compact import SHARED, ModelProjection, Projection, fit_projection, fit_projection_from_moments
from groundret.training.compact_refine import RefineConf, refine

DEFAULT_DIMS = 4096
DEFAULT_POWER = 0.5
DEFAULT_SHRINKAGE = 0.1
MAX_FIT = 4000  # fit embeddings per texture at most (evenly spaced): bounded memory on big maps
CODEBOOK_ROWS = 16384  # a region model's fit rows kept (float16, evenly spaced) to fit its product quantiser
VAL_FRACTION = 0.1


def _spaced(paths: list[str], n: int) -> list[str]:
    if len(paths) <= n:
        return list(paths)
    return [paths[i] for i in np.unique(np.linspace(0, len(paths) - 1, n).round().astype(int))]


def _split(texture: Texture) -> tuple[list[str], np.ndarray, list[str], np.ndarray]:
    """Training-sequence images with poses: (fit paths, their poses (n, 3, 3), held-out paths, poses)."""
    from groundret.training.validation import split_validation

    held = split_validation(texture, VAL_FRACTION, 1000)
    fit, fit_p, val, val_p = [], [], [], []
    for name in texture.train_sequences:
        seq = texture.sequences[name]
        if seq.poses is None:
            continue
        for path, pose in zip(seq.paths, seq.poses):
            (val if path in held else fit).append(path)
            (val_p if path in held else fit_p).append(pose)
    return fit, np.asarray(fit_p, np.float64).reshape(-1, 3, 3), val, np.asarray(val_p, np.float64).reshape(-1, 3, 3)


def _texture_embeddings(texture: Texture, loaded: Any, batch: int, whole_fit: bool = True) -> dict[str, Any]:
    """Full embeddings of one texture: reference variants [(R, D), ...], fit images (n, D), held-out (m, D).
    ``whole_fit`` False (a region model, fitted on the fit images' region vectors instead): the
    fit images' paths and poses only, their whole-image embeddings not computed ((0, D))."""
    from groundret.retrieval.embed import embed_texture

    fit, fit_p, val, val_p = _split(texture)
    fit_i = _spaced(list(range(len(fit))), MAX_FIT // 2)
    fit, fit_p = [fit[i] for i in fit_i], fit_p[fit_i] if len(fit_p) else fit_p
    refs = _spaced(list(texture.database.paths), MAX_FIT // 2)
    sigmas = list(loaded.model.conf.reference_blur) if loaded.on_local_features else []
    variants = [embed_texture(texture, refs, loaded, batch)]
    variants += [embed_texture(texture, refs, loaded, batch, blur_sigma=s) for s in sigmas]
    fit_emb = embed_texture(texture, fit if whole_fit else [], loaded, batch)
    return {"refs": refs, "variants": variants, "fit_paths": fit, "fit": fit_emb, "fit_poses": fit_p,
            "val": embed_texture(texture, val, loaded, batch), "val_poses": val_p}


def _region_fit(texture: Texture, loaded: Any, paths: list[str], batch: int, scale: int,
                moments: Any = None) -> dict[str, Any]:
    """The cnn family with region vectors (``DenseConf.regions`` > 1): the fit set is every
    region vector (whole image and windows) of ``paths`` (the sampled references and training
    images), since every one of them is projected and searched. Streamed a batch of images at a
    time into their mean and covariance (``compact.MomentAccumulator``: (D, D) memory, not
    N x R x D), keeping an evenly spaced sample of CODEBOOK_ROWS rows (float16) for the product
    quantiser. {} for a model without regions."""
    from groundret.models.dense_cnn import region_count
    from groundret.models.compact import MomentAccumulator
    from groundret.retrieval.embed import region_batches

    if scale <= 1 or not paths:
        return {}
    per_image, dim = region_count(scale), int(loaded.model.embedding_dim)
    moments = MomentAccumulator(dim) if moments is None else moments  # given: one fit over several floors
    chosen = np.asarray(_spaced(list(range(len(paths) * per_image)), CODEBOOK_ROWS), np.int64)
    sample = np.empty((len(chosen), dim), np.float16)
    for start, emb in region_batches(texture, paths, loaded, scale, batch):
        rows = emb.reshape(-1, emb.shape[-1])
        moments.add(rows)
        lo, hi = np.searchsorted(chosen, [start * per_image, (start + len(emb)) * per_image])
        sample[lo:hi] = rows[chosen[lo:hi] - start * per_image]
    return {"moments": moments, "sample": sample}


def _fit(x: np.ndarray, dims: int, blocks: int, power: float, shrink: float, pq: int) -> Projection:
    """The projection of fit set ``x`` (N, D), quantised (``_quantised``) on it."""
    return _quantised(fit_projection(x, dims, blocks, power, shrink), x, pq)


def _quantised(proj: Projection, sample: np.ndarray, pq: int) -> Projection:
    """With ``pq`` > 0 sub-quantisers: ``proj``'s components rounded to float16 (the checkpoint then
    keeps them in half the bytes; the codes' error is far larger) and its product-quantiser
    codebook fitted on ``sample`` (N, D) projected; ``proj`` as it is otherwise."""
    from groundret.models.compact import fit_codebook

    if pq:
        proj.components = proj.components.astype(np.float16).astype(np.float32)
        proj.codebook = fit_codebook(proj.apply(sample), pq)
    return proj


def _overlap(texture: Texture, poses: np.ndarray, refs: list[str]) -> Any:
    from groundret.geometry.overlap import overlap_matrix

    rows = [texture.database.paths.index(p) for p in refs] if len(refs) != len(texture.database) else None
    ref_poses = texture.database.poses if rows is None else texture.database.poses[rows]
    return overlap_matrix(poses, ref_poses, texture.image_size)


def _overlaps_of(texture: Texture, emb: dict, side: str) -> Any:
    """(n, R) CSR overlaps of ``emb``'s ``side`` images ("fit" or "val") with its sampled
    references, computed once per texture (the refinement and the penalty refit both read them)."""
    key = f"{side}_overlap"
    if key not in emb:
        emb[key] = _overlap(texture, emb[f"{side}_poses"], emb["refs"]).tocsr()
    return emb[key]


def _val_recall(queries: np.ndarray, variants: list[np.ndarray], penalty: np.ndarray, overlap: Any, k: int) -> dict:
    from groundret.metrics import recall_at_k
    from groundret.models.netvlad import rank_with_penalties, squared_distances

    # only queries that overlap one of the sampled references (on a big map most held-out queries
    # overlap none of them, and would count as failures whatever the ranking)
    has = np.asarray((overlap > 0).sum(axis=1)).ravel() > 0
    queries, overlap = queries[has], overlap[has]
    if not len(queries):
        return {"R0": None, "failures": 0, "queries": 0, "k": int(k)}
    idx = rank_with_penalties([squared_distances(queries, v) for v in variants], penalty, k)
    rec, fail = recall_at_k(overlap, idx)
    return {"R0": float(np.nan_to_num(rec[0])), "R20": float(np.nan_to_num(rec[20])), "failures": int(fail),
            "queries": int(len(queries)), "k": int(k)}


def _refined(texture: Texture, emb: dict, proj: Projection, penalty: np.ndarray, conf: RefineConf, log) -> Projection:
    """``proj`` refined by distillation (``compact_refine``), the best held-out step kept."""
    from groundret.training.validation import val_k

    k = val_k(None, len(emb["refs"]))
    ov = _overlaps_of(texture, emb, "val") if len(emb["val"]) else None

    def validate(p: Projection) -> dict:
        return _val_recall(p.apply(emb["val"]), [p.apply(v) for v in emb["variants"]], penalty, ov, k)
    truth = _overlaps_of(texture, emb, "fit").toarray() if conf.overlap_weight > 0 and len(emb["fit"]) else None
    refined, info = refine(proj, emb["fit"], emb["variants"], penalty, k, conf, validate if ov is not None else None, log,
                           overlap=truth)
    refined.info = {**proj.info, "refine": {"steps": info["steps"], "kept_step": info["kept_step"], "tau": info.get("tau"),
                                            "overlap_weight": conf.overlap_weight,
                                            "validation": [[s, v] for s, v in info["validation"]]}}
    return refined


def _r0(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def _finish(texture: Texture, emb: dict, proj: Projection, base_penalty: np.ndarray, refit: bool, log) -> dict:
    """Refit the variant penalties in the projected space (NetVLAD); validation R_0@k full and projected."""
    from groundret.training.netvlad import fit_variant_penalties
    from groundret.training.validation import val_k

    k = val_k(None, len(emb["refs"]))
    pv = [proj.stored(proj.apply(v)) for v in emb["variants"]]
    penalty = base_penalty
    if refit and len(pv) > 1 and len(emb["fit"]):
        penalty, _ = fit_variant_penalties(pv, proj.apply(emb["fit"]), _overlaps_of(texture, emb, "fit"), k)
    report: dict = {}
    if len(emb["val"]):
        ov = _overlaps_of(texture, emb, "val")
        report = {"full": _val_recall(emb["val"], emb["variants"], base_penalty, ov, k),
                  "projected": _val_recall(proj.apply(emb["val"]), pv, penalty, ov, k)}
        # a region model's references have 1 + windows vectors; its validation is of the whole image
        shape = (f"{emb['region_count']} region vectors per reference, whole-image"
                 if emb.get("region_count") else f"{len(pv)} vector(s) per reference,")
        full, projected = (_r0(report[side]["R0"]) for side in ("full", "projected"))
        log(f"project: {texture.name}: {proj.dims} dims ({shape} held-out R_0@{k} full {full} -> projected {projected} "
            f"(failures {report['full']['failures']} -> {report['projected']['failures']} of "
            f"{report['full']['queries']} held-out queries that overlap a sampled reference)")
    else:
        log(f"project: {texture.name}: {proj.dims} dims; no held-out images to validate on")
    return {"penalty": np.asarray(penalty, np.float32), "validation": report}


def main(conf: dict, data: Path, out: Path, log=print) -> Path:
    """Fit the projection of ``conf["model"]`` on ``data`` and write the projected checkpoint ``out``.

    conf keys: ``model`` (checkpoint path), ``dims`` (outputs per embedding vector, <= the
    embedding's), ``float16`` (store reference embeddings as float16), ``pq`` (store each reference
    vector as that many one-byte product-quantiser codes; 0: not), ``power``, ``shrinkage``
    (whitening), ``blocks`` (None: one per NetVLAD cluster, 1 for a CNN), ``textures`` (names or None).
    """
    from groundret.cache import file_digest
    from groundret.models.checkpoint import load_model, read_checkpoint, write_state

    model_path = Path(conf["model"])
    raw = read_checkpoint(model_path)
    loaded = load_model(model_path)
    if loaded.projection is not None:
        raise InputError(model_path, "checkpoint already has a projection; project the full-embedding model it came from")
    dim = int(loaded.model.embedding_dim)
    dims = int(conf.get("dims", DEFAULT_DIMS))
    if not 0 < dims <= dim:
        raise InputError(model_path, f"--dims must be in [1, {dim}] (the model's embedding has {dim} dimensions), got {dims}")
    power, shrink = float(conf.get("power", DEFAULT_POWER)), float(conf.get("shrinkage", DEFAULT_SHRINKAGE))
    if not (0 <= power <= 1 and shrink >= 0):
        raise InputError(None, f"--power must be in [0, 1] and --shrinkage >= 0, got {power}, {shrink}")
    pq = int(conf.get("pq") or 0)
    if pq < 0 or (pq and conf.get("float16")):
        raise InputError(None, f"--pq must be positive and cannot go with --float16 (codes are not floats), got {pq}")
    if pq and dims % pq:
        raise InputError(None, f"--pq {pq} must divide --dims {dims}")
    local = loaded.on_local_features
    refine_conf = RefineConf(steps=int(conf.get("refine") or 0),
                             overlap_weight=float(conf.get("refine_overlap", RefineConf.overlap_weight))).check()
    if refine_conf.steps and not local:
        raise InputError(model_path, "--refine is for NetVLAD models (its fit set is held per texture); this one is not")
    per_texture = hasattr(loaded.model, "for_texture")  # the cnn family (groundret.models.dense_cnn)
    if per_texture:
        from groundret.models.dense_cnn import region_count
        from groundret.retrieval.methods.dml import region_scale

        scale = region_scale(loaded, None)
    blocks = conf.get("blocks") or (loaded.model.conf.clusters if local else 1)
    if dim % int(blocks):
        raise InputError(None, f"--blocks {blocks} does not divide the embedding ({dim} dimensions)")
    if per_texture and scale > 1 and int(blocks) != 1:
        raise InputError(None, f"--blocks {blocks}: a region-vector model's projection has one block")
    folders = [Path(d) for d in (data if isinstance(data, (list, tuple)) else [data])]
    floors = {}  # name (FOLDER/texture where several folders are given) -> texture
    for folder in folders:
        for name, texture in load_dataset(folder, conf.get("textures")).textures.items():
            floors[name if len(folders) == 1 else f"{folder.name}/{name}"] = texture
    batch = int(conf.get("batch_size", 256))
    # a cnn model for every floor gets one projection for every floor, fitted on all of them
    shared_dense = per_texture and getattr(loaded.model, "shared", False)
    shared_fit: dict[str, Any] = {"moments": None, "samples": []}
    embs = {}
    for key, texture in floors.items():
        if local:
            loaded.model.head(texture.name, model_path)  # a texture without a head: one-line error
        # the cnn family: this texture's network (one without it: a one-line error)
        own = loaded.for_texture(texture)
        regions = per_texture and scale > 1
        emb = embs[key] = _texture_embeddings(texture, own, batch, whole_fit=not regions)
        if regions:
            emb["region_count"] = region_count(scale)
            if shared_dense:  # one accumulator over every floor, a codebook sample of each
                if shared_fit["moments"] is None:
                    from groundret.models.compact import MomentAccumulator

                    shared_fit["moments"] = MomentAccumulator(dim)
                fitted = _region_fit(texture, own, [*emb["refs"], *emb["fit_paths"]], batch, scale, shared_fit["moments"])
                shared_fit["samples"].append(fitted["sample"])
                continue
            # fitted here, so one texture's moments (D x D) and codebook sample are held at a time
            fitted = _region_fit(texture, own, [*emb["refs"], *emb["fit_paths"]], batch, scale)
            emb["region_projection"] = _quantised(fit_projection_from_moments(fitted["moments"], dims, power, shrink),
                                                  fitted["sample"], pq)
    if not embs:
        raise InputError(folders[0], "no texture to fit a projection on")
    if shared_fit["moments"] is not None:
        sample = np.concatenate(shared_fit["samples"])
        sample = sample[np.asarray(_spaced(list(range(len(sample))), CODEBOOK_ROWS), np.int64)]
        proj = _quantised(fit_projection_from_moments(shared_fit["moments"], dims, power, shrink), sample, pq)
        proj.info["validation"] = {name: _finish(floors[name], emb, proj, np.zeros(1, np.float32), False, log)["validation"]
                                   for name, emb in embs.items()}
        embs = {}  # fitted: not again below
    projections: dict[str, Projection] = {}
    if shared_fit["moments"] is not None:
        projections[SHARED] = proj
        scope = "shared"
    elif local:
        for name, emb in embs.items():
            penalty = loaded.model.head(name, model_path).variant_penalty.numpy()
            fit_set = np.concatenate([emb["fit"], *emb["variants"]])
            fitted = fit_projection(fit_set, dims, int(blocks), power, shrink)
            if refine_conf.steps:
                fitted = _refined(floors[name], emb, fitted, penalty, refine_conf, log)
            proj = _quantised(fitted, fit_set, pq)
            done = _finish(floors[name], emb, proj, penalty, True, log)
            proj.penalty, proj.info["validation"] = done["penalty"], done["validation"]
            projections[name] = proj
        scope = "texture"
    elif per_texture:
        for name, emb in embs.items():
            proj = emb.get("region_projection")
            if proj is None:
                proj = _fit(np.concatenate([emb["fit"], *emb["variants"]]), dims, int(blocks), power, shrink, pq)
            proj.info["validation"] = _finish(floors[name], emb, proj, np.zeros(1, np.float32), False, log)["validation"]
            projections[name] = proj
        scope = "texture"
    else:
        pooled = np.concatenate([x for emb in embs.values() for x in (emb["fit"], *emb["variants"])])
        proj = _fit(pooled, dims, int(blocks), power, shrink, pq)
        proj.info["validation"] = {name: _finish(floors[name], emb, proj, np.zeros(1, np.float32), False, log)["validation"]
                                   for name, emb in embs.items()}
        projections[SHARED] = proj
        scope = "shared"
    storage = "pq" if pq else "float16" if conf.get("float16") else "float32"
    model_proj = ModelProjection(projections, storage, scope,
                                 {"source": str(model_path), "source_sha256": file_digest(model_path),
                                  "data": str(folders[0]) if len(folders) == 1 else [str(f) for f in folders],
                                  "requested_dims": dims})
    tensors, pconf = model_proj.state()
    state = {key: value for key, value in raw.items() if key not in ("optimizer", "rng_torch")}
    state.update(config=json.dumps(raw["config"]), history=json.dumps(raw.get("history", {})),
                 projection=tensors, projection_config=json.dumps(pconf))
    write_state(Path(out), state)
    return Path(out)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", type=Path, help="full-embedding DML checkpoint (e.g. assets/models/dml_netvlad_demo.pt)")
    parser.add_argument("data", type=Path, nargs="+", help="dataset folder(s) whose training sequences and references fit "
                                                           "the projection")
    parser.add_argument("--dims", type=int, default=DEFAULT_DIMS,
                        help=f"dimensions of each projected vector (default {DEFAULT_DIMS}; fewer where the fit set has fewer directions)")
    parser.add_argument("--out", type=Path, required=True, help="projected checkpoint to write")
    parser.add_argument("--float16", action="store_true", help="keep the reference embeddings (and the index) as float16")
    parser.add_argument("--pq", type=int, default=0, metavar="M",
                        help="keep each reference vector as M one-byte product-quantiser codes (M must divide --dims; "
                             "queries stay unquantised; default 0: not)")
    parser.add_argument("--power", type=float, default=DEFAULT_POWER,
                        help=f"whitening power: 0 plain PCA, 1 full whitening (default {DEFAULT_POWER})")
    parser.add_argument("--shrinkage", type=float, default=DEFAULT_SHRINKAGE,
                        help=f"added to each eigenvalue before whitening, times their mean (default {DEFAULT_SHRINKAGE})")
    parser.add_argument("--blocks", type=int, default=None,
                        help="independent blocks of the embedding (default: one per NetVLAD cluster; 1 for a CNN)")
    parser.add_argument("--refine", type=int, default=0, metavar="STEPS",
                        help="NetVLAD: train the projection so many steps to keep the full embedding's ranking of the "
                             "references and their true overlaps (listwise, from the PCA; the best held-out step kept; default 0: the PCA)")
    parser.add_argument("--refine-overlap", type=float, default=RefineConf.overlap_weight, metavar="W",
                        help="with --refine: the share of the target that is the training images' true overlaps with the "
                             "references, the rest the full embedding's ranking (0 to 1; 0: distillation alone; "
                             f"default {RefineConf.overlap_weight:g})")
    parser.add_argument("--textures", help="comma-separated texture names (default: all)")


def run(args: argparse.Namespace) -> int:
    conf = {"model": args.model, "dims": args.dims, "float16": args.float16, "pq": args.pq, "power": args.power,
            "shrinkage": args.shrinkage, "blocks": args.blocks, "textures": parse_name_list(args.textures),
            "refine": args.refine, "refine_overlap": args.refine_overlap}
    print(main(conf, args.data, args.out))
    return 0
