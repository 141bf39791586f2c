"""Compact embeddings: a (block) PCA-whitening projection stored with a DML checkpoint.

A projection maps an embedding ``x`` (N, D) to ``y`` (N, d), d <= 4,096 for the shipped model:
``y_j = <x_{b(j)} - mu_{b(j)}, w_j>``. The embedding is cut into ``blocks`` equal blocks of
S = D / blocks numbers (NetVLAD: one block per cluster, S = 128; a CNN: one block, S = D);
``w_j`` (S,) is an eigenvector of block ``b(j)``'s covariance, scaled by the whitening
``c ((lambda_j + eps mean_lambda) / mean_lambda) ** (-power / 2)``. The d components are the
d largest eigenvalues over all blocks (a rare cluster gets fewer than a common one).
``power`` 0 is plain PCA; 1 is full whitening; ``eps`` (shrinkage) keeps the small
eigenvalues from being blown up. ``c`` keeps the fit set's total variance, so distances keep
the scale of the full embedding (the overlap-loss scale, and that of the variant penalties).

Fitted by ``groundret project`` (``groundret.training.projection``); applied by
``groundret.retrieval.methods.dml``. In a checkpoint (``groundret.models.checkpoint``): the
tensors under ``projection`` (``<scope>/mean``, ``<scope>/components``, ``<scope>/block_of``),
and ``projection_config``, a JSON string with ``format`` = ``PROJECTION_FORMAT``, ``storage``
(``float32`` or ``float16``: how the reference embeddings are kept), ``scope`` (``texture``:
one projection per NetVLAD head; ``shared``: one, key ``*``, for a CNN) and, per scope key,
``blocks``, ``dims``, ``penalty`` (the variant penalties refitted in the projected space, or
null). A checkpoint without these keys is a full-embedding model, as before.

Storage ``pq`` (``groundret project --pq M``): every reference vector is kept as M one-byte codes
of a product quantiser over the projected vectors (Jegou et al. 2011): the d outputs cut into M
runs of d / M, each coded by the nearest of <= 256 centroids of its run (k-means by faiss on the
fit set's projected vectors), tensor ``<scope>/codebook`` (M, K, d / M). A query stays unquantised;
its distance to a reference is the distance to the reference's reconstruction (asymmetric).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from groundret.errors import InputError

PROJECTION_FORMAT = "groundret-projection-1"
STORAGES = ("float32", "float16", "pq")
PQ_CENTROIDS = 256  # one byte a code
# A streamed fit asks LAPACK for the leading ``dims`` eigenpairs only (MRRR) where the covariance
# has at least this many times as many dimensions: on a 4,096-d covariance, 2 cores, 128 to
# 1,024 of them took 4.7-6.9 s against 9.7-11.2 s for all (2,048: 18.6 s).
SUBSET_SHARE = 4
ENCODE_ROWS = 4096  # vectors encoded at a time: bounded memory
SHARED = "*"


@dataclass
class Projection:
    """One fitted projection: (N, D) -> (N, d).

    Attributes:
        mean: (D,) float32. components: (d, S) float32, whitening folded in.
        block_of: (d,) int64, ascending: the block each output reads. blocks: B, D = B S.
        penalty: (V,) float32 squared-distance penalties of the reference variants in the
            projected space (NetVLAD), or None.
        info: what the fit measured (JSON-serialisable).
        codebook: (M, K, d / M) float32 product-quantiser centroids (storage ``pq``), or None.
    """

    mean: np.ndarray
    components: np.ndarray
    block_of: np.ndarray
    blocks: int
    penalty: np.ndarray | None = None
    info: dict = field(default_factory=dict)
    codebook: np.ndarray | None = None

    @property
    def input_dim(self) -> int:
        return int(self.mean.shape[0])

    @property
    def dims(self) -> int:
        return int(self.components.shape[0])

    def apply(self, x: np.ndarray) -> np.ndarray:
        """(N, D) float -> (N, d) float32."""
        x = np.asarray(x, np.float32)
        if x.ndim != 2 or x.shape[1] != self.input_dim:
            raise ValueError(f"projection expects (N, {self.input_dim}) embeddings, got {x.shape}")
        s = self.input_dim // self.blocks
        xc = (x - self.mean).reshape(len(x), self.blocks, s)
        out = np.empty((len(x), self.dims), np.float32)
        cuts = np.searchsorted(self.block_of, np.arange(self.blocks + 1))
        for b in np.unique(self.block_of):
            lo, hi = cuts[b], cuts[b + 1]
            out[:, lo:hi] = xc[:, b, :] @ self.components[lo:hi].T
        return out

    def encode(self, y: np.ndarray) -> np.ndarray:
        """(N, d) projected vectors -> (N, M) uint8 codes: each run's nearest centroid (ties: the lower)."""
        book = self.codebook
        m, _, sub = book.shape
        y = np.asarray(y, np.float32)
        codes = np.empty((len(y), m), np.uint8)
        book_sq = np.einsum("mkd,mkd->mk", book, book)
        for a in range(0, len(y), ENCODE_ROWS):
            part = y[a:a + ENCODE_ROWS]
            for j in range(m):  # ||y - c||^2 up to the constant ||y||^2
                d = part[:, j * sub:(j + 1) * sub] @ book[j].T
                d *= -2.0
                d += book_sq[j]
                codes[a:a + len(part), j] = d.argmin(axis=1)
        return codes

    def decode(self, codes: np.ndarray) -> np.ndarray:
        """(N, M) codes -> (N, d) float32 reconstructions."""
        m, k, sub = self.codebook.shape
        table = np.ascontiguousarray(self.codebook, np.float32).reshape(m * k, sub)
        # one flat gather of whole centroids (2.5x the speed of indexing by (run, code) pairs)
        rows = np.add(np.asarray(codes), np.arange(m, dtype=np.int32) * k, dtype=np.int32)
        return np.take(table, rows, axis=0).reshape(len(rows), m * sub)

    def stored(self, y: np.ndarray) -> np.ndarray:
        """The values a reference's projected vectors (N, d) are searched as: their product-quantiser
        reconstructions where this projection has a codebook, else ``y``."""
        return y if self.codebook is None else self.decode(self.encode(y))

    def tensors(self, key: str) -> dict[str, Any]:
        import torch

        comp = np.ascontiguousarray(self.components, np.float32)
        if np.array_equal(comp.astype(np.float16).astype(np.float32), comp):  # float16 values: half the file, exactly
            comp = comp.astype(np.float16)
        out = {f"{key}/mean": torch.from_numpy(np.ascontiguousarray(self.mean, np.float32)),
               f"{key}/components": torch.from_numpy(comp),
               f"{key}/block_of": torch.from_numpy(np.ascontiguousarray(self.block_of, np.int64))}
        if self.codebook is not None:
            out[f"{key}/codebook"] = torch.from_numpy(np.ascontiguousarray(self.codebook, np.float32))
        return out

    def meta(self) -> dict:
        return {"blocks": int(self.blocks), "dims": self.dims,
                "penalty": None if self.penalty is None else [float(v) for v in self.penalty], "fit": self.info,
                "pq": None if self.codebook is None else int(self.codebook.shape[0])}


class DecodedOnRead:
    """(N, R, d) float32 vectors kept in another form and made on indexing: ``rows[a:b]`` or
    ``rows[items]`` gives those items' (n, R, d) values, so a search reads a block at a time.
    Subclasses set ``shape`` and define ``__getitem__``."""

    shape: tuple[int, int, int]

    def __len__(self) -> int:
        return self.shape[0]

    @property
    def decoded_bytes(self) -> int:
        """Bytes of all the vectors as float32."""
        n, r, d = self.shape
        return n * r * d * 4


class CodedVectors(DecodedOnRead):
    """Product-quantised vectors kept as their (N, R, M) uint8 codes, their reconstructions made on
    reading (M bytes a vector instead of 4 d)."""

    def __init__(self, codes: np.ndarray, projection: Projection) -> None:
        self.codes = np.asarray(codes, np.uint8)
        self.projection = projection
        n, r, _ = self.codes.shape
        self.shape = (n, r, projection.dims)

    def __getitem__(self, items: Any) -> np.ndarray:
        part = self.codes[items]
        return self.projection.decode(part.reshape(-1, part.shape[-1])).reshape(part.shape[:-1] + (self.shape[2],))


def fit_codebook(y: np.ndarray, subquantizers: int, seed: int = 1234) -> np.ndarray:
    """Product-quantiser centroids (M, K, d / M) for projected vectors (N, d): faiss k-means per run,
    K = min(256, N). Raises InputError where M does not divide d."""
    import faiss

    y = np.ascontiguousarray(y, np.float32)
    n, d = y.shape
    m = int(subquantizers)
    if m <= 0 or d % m:
        raise InputError(None, f"--pq {m} must divide the projected vectors' {d} dimensions")
    if n < 2:
        raise InputError(None, f"a product quantiser needs at least 2 fit vectors, got {n}")
    k = min(PQ_CENTROIDS, n)
    sub = d // m
    book = np.empty((m, k, sub), np.float32)
    for j in range(m):
        km = faiss.Kmeans(sub, k, niter=25, seed=seed + j, min_points_per_centroid=1)  # subsamples past 256 K
        km.train(np.ascontiguousarray(y[:, j * sub:(j + 1) * sub]))
        book[j] = km.centroids
    return book


def _block_eigen(xc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centred (N, S) -> eigenvalues (m,) descending and eigenvectors (m, S) of its covariance."""
    n = max(len(xc) - 1, 1)
    if xc.shape[1] > len(xc):  # more dimensions than samples (rank <= N): the (N, N) Gram matrix's
        # eigenpairs, each mapped back through xc (as the SVD's, several times faster for N << S)
        lam, u = np.linalg.eigh(xc @ xc.T)
        order = np.argsort(lam)[::-1]
        lam, u = lam[order], u[:, order]
        keep = lam > max(float(lam[0]), 1e-300) * 1e-12  # directions the rounding did not make up
        vt = (u[:, keep].T @ xc) / np.sqrt(lam[keep])[:, None]
        return lam[keep] / n, vt
    vals, vecs = np.linalg.eigh(xc.T @ xc / n)
    order = np.argsort(vals)[::-1]
    return vals[order], vecs[:, order].T


def fit_projection(x: np.ndarray, dims: int, blocks: int = 1, power: float = 0.5, shrinkage: float = 0.1) -> Projection:
    """Fit on (N, D) embeddings: the ``dims`` largest principal directions over ``blocks`` blocks,
    whitened with ``power`` and ``shrinkage`` (module docstring). Fewer outputs where the fit
    set has fewer non-zero directions (rank-limited: N samples give at most N - 1 per block)."""
    x = np.asarray(x, np.float64)
    n, d_in = x.shape
    if blocks <= 0 or d_in % blocks:
        raise ValueError(f"{blocks} blocks do not divide the embedding ({d_in} numbers)")
    if n < 2:
        raise InputError(None, f"a projection needs at least 2 fit embeddings, got {n}")
    s = d_in // blocks
    mean = x.mean(0)
    xc = (x - mean).reshape(n, blocks, s)
    vals, vecs, owner = [], [], []
    for b in range(blocks):
        lam, vec = _block_eigen(xc[:, b, :])
        vals.append(lam)
        vecs.append(vec)
        owner.append(np.full(len(lam), b))
    return _whitened(mean, np.concatenate(vals), np.concatenate(vecs), np.concatenate(owner), blocks, n, dims,
                     power, shrinkage)


def fit_projection_from_moments(moments: "MomentAccumulator", dims: int, power: float = 0.5,
                                shrinkage: float = 0.1) -> Projection:
    """As ``fit_projection`` with one block, from a streamed mean and covariance (the fit set
    never held: (D, D) memory however many rows were added)."""
    if moments.n < 2:
        raise InputError(None, f"a projection needs at least 2 fit embeddings, got {moments.n}")
    rows = moments.rows()
    if rows is not None:  # fewer rows than dimensions, all kept: the exact fit of them (their Gram matrix)
        return fit_projection(rows, dims, 1, power, shrinkage)
    mean, cov = moments.mean_and_covariance()
    d = len(cov)
    if 0 < dims and SUBSET_SHARE * dims <= d:  # only the leading dims pairs: about twice as fast (see SUBSET_SHARE)
        from scipy.linalg import eigh

        lam, vec = eigh(cov, subset_by_index=[d - dims, d - 1], driver="evr")
    else:
        lam, vec = np.linalg.eigh(cov)
    lam = np.maximum(lam, 0.0)  # rounding: a covariance has no negative eigenvalue
    order = np.argsort(lam)[::-1]
    return _whitened(mean, lam[order], vec[:, order].T, np.zeros(len(lam), np.int64), 1, moments.n, dims, power, shrinkage,
                     total=float(np.trace(cov)))


def _whitened(mean: np.ndarray, lam: np.ndarray, vec: np.ndarray, owner: np.ndarray, blocks: int, n: int, dims: int,
              power: float, shrinkage: float, total: float | None = None) -> Projection:
    """The projection onto the ``dims`` largest of eigenvalues ``lam`` (m,) with eigenvectors
    ``vec`` (m, S) of blocks ``owner`` (m,), whitened (module docstring). ``total``: the sum of
    all the covariance's eigenvalues where ``lam`` holds only the leading ones (its trace)."""
    total = float(lam.sum()) if total is None else total
    keep = np.flatnonzero(lam > max(float(lam.max()), 1e-30) * 1e-9)
    keep = keep[np.argsort(-lam[keep], kind="stable")][:dims]
    keep = keep[np.lexsort((-lam[keep], owner[keep]))]  # by block, then by eigenvalue
    lam_k = lam[keep]
    mean_lam = float(lam_k.mean())
    scale = ((lam_k + shrinkage * mean_lam) / mean_lam) ** (-power / 2.0)
    scale *= np.sqrt(lam_k.sum() / max(float((scale * scale * lam_k).sum()), 1e-30))
    info = {"fit_embeddings": int(n), "requested_dims": int(dims), "power": float(power), "shrinkage": float(shrinkage),
            "variance_kept": float(lam_k.sum() / total) if total > 0 else 1.0}
    return Projection(mean.astype(np.float32), (vec[keep] * scale[:, None]).astype(np.float32), owner[keep].astype(np.int64),
                      blocks, None, info)


class MomentAccumulator:
    """Streaming mean and covariance of (N, D) rows: ``add`` batches of rows, memory (D, D)
    float64 whatever N. Rows are shifted by the first batch's mean before their products are
    summed (float32 products per ``ROWS`` rows, float64 totals), which keeps the covariance from
    cancelling where the mean is large against the spread. While there are fewer rows than
    dimensions they are kept as well (at most (D, D) float32): ``rows`` gives them."""

    ROWS = 4096

    def __init__(self, dim: int) -> None:
        self.n = 0
        self.shift: np.ndarray | None = None
        self.total = np.zeros(dim, np.float64)
        self.scatter = np.zeros((dim, dim), np.float64)
        self._kept: list[np.ndarray] | None = []

    def rows(self) -> np.ndarray | None:
        """(N, D) float32: every row added, while N < D; None past that."""
        if self._kept is None:
            return None
        return np.concatenate(self._kept) if self._kept else np.zeros((0, len(self.total)), np.float32)

    def add(self, x: np.ndarray) -> None:
        """(n, D) rows more."""
        x = np.asarray(x, np.float32)
        if not len(x):
            return
        if self._kept is not None and self.n + len(x) < len(self.total):
            self._kept.append(x.copy())
        else:
            self._kept = None
        if self.shift is None:
            self.shift = x.mean(0, dtype=np.float64).astype(np.float32)
        for a in range(0, len(x), self.ROWS):
            xs = x[a:a + self.ROWS] - self.shift
            self.n += len(xs)
            self.total += xs.sum(0, dtype=np.float64)
            self.scatter += xs.T @ xs

    def mean_and_covariance(self) -> tuple[np.ndarray, np.ndarray]:
        """(D,) mean and (D, D) covariance (n - 1 normalised) of every row added."""
        m = self.total / self.n
        cov = (self.scatter - self.n * np.outer(m, m)) / max(self.n - 1, 1)
        return self.shift.astype(np.float64) + m, (cov + cov.T) / 2.0


@dataclass
class ModelProjection:
    """The projections of one checkpoint: one per texture (``scope`` texture) or one shared."""

    projections: dict[str, Projection]
    storage: str = "float32"
    scope: str = "texture"
    config: dict = field(default_factory=dict)

    def for_texture(self, texture: str, path: Path | None = None) -> Projection:
        if self.scope == "shared":
            return self.projections[SHARED]
        if texture not in self.projections:
            raise InputError(path, f"this model's projection has no entry for texture {texture!r} (fitted on: "
                                   f"{', '.join(sorted(self.projections))}); run groundret project on a dataset with it")
        return self.projections[texture]

    def state(self) -> tuple[dict, dict]:
        """(tensors, config): the ``projection`` and ``projection_config`` entries of a checkpoint."""
        tensors: dict[str, Any] = {}
        for key, proj in self.projections.items():
            tensors.update(proj.tensors(key))
        conf = {**self.config, "format": PROJECTION_FORMAT, "storage": self.storage, "scope": self.scope,
                "entries": {key: proj.meta() for key, proj in self.projections.items()}}
        return tensors, conf

    @classmethod
    def from_raw(cls, raw: dict, path: Path | None = None) -> "ModelProjection | None":
        """From a read checkpoint dict: None where it has no projection; InputError where it is broken."""
        conf = raw.get("projection_config")
        if conf is None:
            return None
        tensors = raw.get("projection") or {}
        try:
            if conf.get("format") != PROJECTION_FORMAT:
                raise InputError(path, f"unknown projection format {conf.get('format')!r} (this version reads {PROJECTION_FORMAT!r})")
            storage, scope = conf["storage"], conf["scope"]
            if storage not in STORAGES or scope not in ("texture", "shared"):
                raise ValueError(storage, scope)
            out = {}
            for key, meta in conf["entries"].items():
                pen = meta.get("penalty")
                book = tensors.get(f"{key}/codebook")
                out[key] = Projection(tensors[f"{key}/mean"].numpy().astype(np.float32),
                                      tensors[f"{key}/components"].numpy().astype(np.float32),
                                      tensors[f"{key}/block_of"].numpy().astype(np.int64), int(meta["blocks"]),
                                      None if pen is None else np.asarray(pen, np.float32), dict(meta.get("fit", {})),
                                      None if book is None else book.numpy().astype(np.float32))
                proj = out[key]
                if proj.components.shape[0] != len(proj.block_of) or proj.input_dim % proj.blocks \
                        or proj.components.shape[1] != proj.input_dim // proj.blocks:
                    raise ValueError(key)
                if (storage == "pq") != (proj.codebook is not None) or (proj.codebook is not None and (
                        proj.codebook.ndim != 3 or proj.codebook.shape[0] * proj.codebook.shape[2] != proj.dims
                        or not 0 < proj.codebook.shape[1] <= PQ_CENTROIDS)):
                    raise ValueError(key)
        except InputError:
            raise
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InputError(path, f"checkpoint projection is broken ({type(exc).__name__})") from None
        if scope == "shared" and SHARED not in out:
            raise InputError(path, "checkpoint projection is broken (no shared entry)")
        rest = {k: v for k, v in conf.items() if k not in ("format", "storage", "scope", "entries")}
        return cls(out, storage, scope, rest)
