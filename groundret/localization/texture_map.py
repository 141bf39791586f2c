"""The map one query is matched against: a texture's reference keypoints placed in map
pixels through the reference poses, and the nearest-neighbour search over their descriptors."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from groundret.data.dataset import Texture
from groundret.localization.conf import LocalizeConf
from groundret.nn.bf16 import bf16_supported
from groundret.nn.knn import BF16Screen, TorchSearch, exact_l2_neighbours
from groundret.models.local_features import FeatureConf, extraction_threads

# Sign of a feature's keypoint angle in the y-down image frame: +1 when the angle a means
# the direction (cos a, sin a) in (u, v) pixels (OpenCV SIFT and ORB: measured with rotated
# images, see tests). Descriptor-only types take their angle from the SIFT detector.
ANGLE_SIGN: dict[str, float] = {"sift": 1.0, "orb": 1.0, "akaze": 1.0, "brisk": 1.0, "latch": 1.0, "brief": 1.0,
                                "learned": 1.0}

# Where a feature's keypoint (x, y) = (0, 0) lies in SPEC pixels (origin at the top-left
# *corner*): OpenCV reports pixel-centre coordinates, and SIFT's 2x upsampled base octave
# shifts them by a further -0.25 (measured with Gaussian blobs at known sub-pixel positions).
KEYPOINT_OFFSET: dict[str, float] = {"sift": 0.25, "latch": 0.25, "brief": 0.25,
                                     "learned": 0.5, "orb": 0.5, "akaze": 0.5, "brisk": 0.5}

# With matcher "bf", float descriptors up to this many rows (a top-k's references) are matched
# by one torch product + top-k; more (all references) by faiss's flat index.
SMALL_MAP_ROWS = 60_000


def to_spec_pixels(keypoints: np.ndarray, feature: FeatureConf) -> np.ndarray:
    """Keypoints (n, 4) from ``features.Extractor`` with x, y moved to SPEC pixel coordinates."""
    out = np.array(keypoints, dtype=np.float32, copy=True)
    out[:, :2] += KEYPOINT_OFFSET.get(feature.name, 0.5) / feature.downscale
    return out


@dataclass
class TextureMap:
    """Reference features of one texture placed in map pixels.

    Attributes:
        xy: (N, 2) float64 map positions of all reference keypoints.
        angle: (N,) float64 keypoint orientation in the map frame, radians.
        descriptors: (N, D) float32 or uint8.
        offsets: (R + 1,) reference r owns rows offsets[r]:offsets[r+1].
        ref_of: (N,) int64 reference index of each row.
    """

    xy: np.ndarray
    angle: np.ndarray
    descriptors: np.ndarray
    offsets: np.ndarray
    ref_of: np.ndarray

    @classmethod
    def build(cls, texture: Texture, conf: LocalizeConf) -> "TextureMap":
        from groundret.models.local_features import texture_features

        feature = conf.reference_feature(texture.image_size)
        return cls.from_feature_set(texture_features(texture, conf=feature), feature, texture.database.poses)

    @classmethod
    def from_feature_set(cls, fs: Any, feature: FeatureConf, poses: np.ndarray) -> "TextureMap":
        """The map of a ``FeatureSet`` extracted with ``feature`` from images at ``poses`` (R, 3, 3)."""
        return cls.from_features(to_spec_pixels(fs.keypoints, feature), fs.descriptors, fs.offsets, poses, feature.name)

    @classmethod
    def from_features(cls, keypoints: np.ndarray, descriptors: np.ndarray, offsets: np.ndarray,
                      poses: np.ndarray, feature: str = "sift") -> "TextureMap":
        """keypoints (N, 4) x, y (SPEC pixels, see ``to_spec_pixels``), response, angle-deg; poses (R, 3, 3)."""
        counts = np.diff(offsets)
        ref_of = np.repeat(np.arange(len(counts), dtype=np.int64), counts)
        T = poses[ref_of] if len(ref_of) else np.zeros((0, 3, 3))
        uv = keypoints[:, :2].astype(np.float64)
        xy = np.einsum("nij,nj->ni", T[:, :2, :2], uv) + T[:, :2, 2]
        a = np.radians(keypoints[:, 3].astype(np.float64))
        d = np.stack([np.cos(a), ANGLE_SIGN[feature] * np.sin(a)], -1)
        dm = np.einsum("nij,nj->ni", T[:, :2, :2], d)
        angle = np.arctan2(dm[:, 1], dm[:, 0])
        return cls(xy, angle, np.ascontiguousarray(descriptors), np.asarray(offsets, np.int64), ref_of)

    def first_keypoints(self, m: int) -> "TextureMap":
        """The map with each reference's first ``m`` rows only (rows are in selection order, so
        those are the m keypoints an extraction with a budget of m would keep)."""
        counts = np.minimum(np.diff(self.offsets), m)
        keep = np.concatenate([np.arange(a, a + c) for a, c in zip(self.offsets[:-1], counts)]) if len(counts) else \
            np.zeros(0, np.int64)
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        return TextureMap(self.xy[keep], self.angle[keep], np.ascontiguousarray(self.descriptors[keep]), offsets,
                          self.ref_of[keep])

    def rows(self, refs: np.ndarray) -> np.ndarray:
        """Row indices of the features of references ``refs`` (R',) int."""
        if len(refs) == 0:
            return np.zeros(0, np.int64)
        return np.concatenate([np.arange(self.offsets[r], self.offsets[r + 1]) for r in refs])

    def subset(self, refs: np.ndarray) -> "TextureMap":
        """The rows of references ``refs`` only, in that order (``ref_of`` keeps the texture's indices)."""
        rows = self.rows(np.asarray(refs, np.int64))
        counts = np.diff(self.offsets)[np.asarray(refs, np.int64)] if len(refs) else np.zeros(0, np.int64)
        return TextureMap(self.xy[rows], self.angle[rows], np.ascontiguousarray(self.descriptors[rows]),
                          np.concatenate([[0], np.cumsum(counts)]).astype(np.int64), self.ref_of[rows])

    @classmethod
    def concatenate(cls, parts: list["TextureMap"], descriptor_dim: int, dtype) -> "TextureMap":
        """Maps of disjoint reference sets, one after the other."""
        if not parts:
            return cls(np.zeros((0, 2)), np.zeros(0), np.zeros((0, descriptor_dim), dtype), np.zeros(1, np.int64), np.zeros(0, np.int64))
        counts = np.concatenate([np.diff(p.offsets) for p in parts])
        return cls(np.concatenate([p.xy for p in parts]), np.concatenate([p.angle for p in parts]),
                   np.ascontiguousarray(np.concatenate([p.descriptors for p in parts])),
                   np.concatenate([[0], np.cumsum(counts)]).astype(np.int64), np.concatenate([p.ref_of for p in parts]))


class ReferenceMap:
    """A texture's reference keypoints for the queries of an inspection, loaded as they are needed.

    Where the feature cache holds the whole texture's reference features (the localize stage
    filled it), they are loaded at once; else each reference is extracted (and cached on its
    own) the first time a query's candidates include it, in threads (OpenCV releases the GIL),
    so that explaining a few queries of a big map costs their candidates, not the map. ``subset(refs)`` gives the
    same rows, in the same order, as ``TextureMap.build(...).subset(refs)``. Thread-safe.
    """

    def __init__(self, texture: Texture, conf: LocalizeConf) -> None:
        import threading

        from groundret.models.local_features import Extractor, texture_features

        self.texture, self.conf = texture, conf
        self.feature = conf.reference_feature(texture.image_size)
        self.lock = threading.Lock()
        probe = Extractor(self.feature)
        self.descriptor_dim, self.dtype = probe.descriptor_dim, probe.descriptor_dtype
        self.parts: dict[int, TextureMap] = {}
        fs = texture_features(texture, conf=self.feature, only_cached=True)
        self.full = None if fs is None else self._cut(TextureMap.from_feature_set(fs, self.feature, texture.database.poses))
        self.extracted = 0  # references extracted here (not loaded from the cache)

    def _cut(self, tmap: TextureMap) -> TextureMap:
        return tmap if self.conf.map_keypoints is None else tmap.first_keypoints(self.conf.map_keypoints)

    def _extract(self, ref: int) -> TextureMap:
        from groundret.models.local_features import texture_features

        db = self.texture.database
        # Cached per reference: the next inspection of these queries extracts nothing.
        fs = texture_features(self.texture, paths=(db.paths[ref],), conf=self.feature)
        part = TextureMap.from_feature_set(fs, self.feature, db.poses[ref:ref + 1])
        part.ref_of[:] = ref
        return self._cut(part)

    @property
    def complete(self) -> bool:
        """Whether every reference is in memory (no query will wait for an extraction)."""
        return self.full is not None or len(self.parts) == len(self.texture.database)

    def _ensure(self, refs: list[int], threads: int | None = None) -> None:
        with self.lock:
            missing = [r for r in dict.fromkeys(refs) if r not in self.parts]
        if not missing:
            return
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(threads or extraction_threads(len(missing))) as pool:
            done = dict(zip(missing, pool.map(self._extract, missing)))
        with self.lock:
            for r, part in done.items():
                if r not in self.parts:
                    self.parts[r] = part
                    self.extracted += 1

    def warm(self, stop: Any = None, chunk: int = 16) -> None:
        """Bring every reference into memory, ``chunk`` at a time, in the calling thread (one
        extraction at a time: a background warm-up leaves the cores to the queries); returns
        early when the ``threading.Event`` ``stop`` is set."""
        if self.full is not None:
            return
        todo = [r for r in range(len(self.texture.database)) if r not in self.parts]
        for a in range(0, len(todo), chunk):
            if stop is not None and stop.is_set():
                return
            self._ensure(todo[a:a + chunk], threads=1)

    def subset(self, refs: np.ndarray) -> TextureMap:
        """The map rows of references ``refs`` (R',), in that order."""
        refs = np.asarray(refs, np.int64)
        if self.full is not None:
            return self.full.subset(refs)
        self._ensure([int(r) for r in refs])
        with self.lock:
            parts = [self.parts[int(r)] for r in refs]
        return TextureMap.concatenate(parts, self.descriptor_dim, self.dtype)


class StoredMap:
    """A texture's reference keypoints read from a feature store (``models.feature_store``),
    only the references asked for: ``subset(refs)`` gives the rows of
    ``TextureMap.build(...).subset(refs)`` (cut to ``map_keypoints``) with memory bounded by
    ``refs``, not the map."""

    def __init__(self, store: Any, texture: Texture, conf: LocalizeConf) -> None:
        self.store, self.texture, self.conf = store, texture, conf
        self.feature = conf.reference_feature(texture.image_size)
        store.entry(self.feature)  # refused here, before any query, where the store lacks these settings

    def subset(self, refs: np.ndarray) -> TextureMap:
        refs = np.asarray(refs, np.int64)
        fs = self.store.read(self.feature, self.texture, refs)
        part = TextureMap.from_feature_set(fs, self.feature, self.texture.database.poses[refs])
        part.ref_of = refs[part.ref_of] if len(refs) else part.ref_of
        return part if self.conf.map_keypoints is None else part.first_keypoints(self.conf.map_keypoints)


def uses_bf16_screen(conf: LocalizeConf, descriptors: np.ndarray) -> bool:
    """Whether ``conf.matcher`` searches these descriptors through the bfloat16 screen: "bf16",
    or "bf" for float descriptors on a CPU with bfloat16 matrix units."""
    if descriptors.dtype == np.uint8:
        return False
    return conf.matcher == "bf16" or (conf.matcher == "bf" and bf16_supported())


def backend_name(conf: LocalizeConf, descriptors: np.ndarray, rows: int) -> str:
    """The nearest-neighbour back end ``conf.matcher`` resolves to for ``rows`` descriptor rows:
    "bf16 screen", "torch", "faiss flat" or "flann"."""
    if uses_bf16_screen(conf, descriptors):
        return "bf16 screen"
    binary = descriptors.dtype == np.uint8
    if not binary and (conf.matcher == "torch" or (conf.matcher == "bf" and rows <= SMALL_MAP_ROWS)):
        return "torch"
    if conf.matcher == "ivf" and not binary:
        return "faiss IVF"
    return "faiss flat" if conf.matcher in ("bf", "bf16", "torch", "faiss", "ivf") else "flann"


def ivf_index(data: np.ndarray, probe: int, seed: int = 0) -> tuple[Any, Any]:
    """faiss IndexIVFFlat over (N, D) float32 rows: ~2 sqrt(N) cells (a power of two, 64 to
    65,536), k-means (10 rounds) on at most 40 rows a cell, ``probe`` cells searched per query.
    Returns (index, its quantizer): the index does not own the quantizer; keep both alive."""
    import faiss

    n, dim = data.shape
    cells = int(min(65536, max(64, 2 ** round(np.log2(max(1.0, 2 * np.sqrt(n)))))))
    cells = max(1, min(cells, n // 8 if n >= 8 else 1))
    quantizer = faiss.IndexFlatL2(dim)
    index = faiss.IndexIVFFlat(quantizer, dim, cells)
    rng = np.random.default_rng(seed)
    sample = data[np.sort(rng.choice(n, min(n, 40 * cells), replace=False))]  # faiss asks for 39 a cell
    index.cp.seed = seed
    index.cp.niter = 10
    index.train(np.ascontiguousarray(sample))
    index.add(data)
    index.nprobe = min(cells, probe)
    return index, quantizer


class Matcher:
    """k-nearest-neighbour search over a fixed set of descriptors (built once).

    Back ends (``conf.matcher``): "bf16", the exact bfloat16 screen of ``nn.knn``
    (the default "bf" where the CPU has bfloat16 matrix units); "torch", float32 products and
    top-k selections in blocks (``nn.knn.TorchSearch``; one per texture, shared by its top-k
    searches as the screen is); "faiss", faiss's flat index; "ivf", faiss's inverted file (approximate: the
    ``ivf_probe`` nearest of ~2 sqrt(N) k-means cells are searched; for maps of millions of
    rows); "flann", OpenCV's approximate kd-tree or LSH.
    "bf" without bfloat16 units: torch for a top-k's few rows, faiss for all references.
    """

    def __init__(self, descriptors: np.ndarray, conf: LocalizeConf, screen: BF16Screen | None = None,
                 rows: np.ndarray | None = None, torch_search: TorchSearch | None = None) -> None:
        self.binary = descriptors.dtype == np.uint8
        self.n = len(descriptors) if rows is None else len(rows)
        self.conf = conf
        self.torch_search = None
        self.screen = None
        self.backend = backend_name(conf, descriptors, self.n)
        if self.n == 0:
            return
        if uses_bf16_screen(conf, descriptors):
            # The screen holds the whole map (made once per texture); ``rows`` picks a top-k's.
            self.screen = screen if screen is not None else BF16Screen(descriptors)
            self.rows = rows
            return
        if self.backend == "torch":
            # For a top-k's few rows, torch's products and top-k selections beat faiss's
            # per-search set-up by ~2x (benchmarks: localize). A search shared by the texture's
            # top-k searches holds the whole map and ``rows`` picks a top-k's; without one, this
            # matcher's own search holds only its rows.
            if torch_search is None and rows is not None:
                self.torch_search, self.rows = TorchSearch(descriptors[rows]), None
            else:
                self.torch_search = torch_search if torch_search is not None else TorchSearch(descriptors)
                self.rows = rows
            return
        if rows is not None:
            descriptors = descriptors[rows]
        exact = conf.matcher in ("bf", "bf16", "torch", "faiss")
        if conf.matcher == "ivf" and not self.binary:
            self.data = np.ascontiguousarray(descriptors, dtype=np.float32)
            self.index, self.quantizer = ivf_index(self.data, conf.ivf_probe, conf.seed)
            return
        if exact or conf.matcher == "ivf":
            import faiss

            if self.binary:
                self.index = faiss.IndexBinaryFlat(descriptors.shape[1] * 8)
            else:
                self.index = faiss.IndexFlatL2(descriptors.shape[1])
            self.data = np.ascontiguousarray(descriptors)
            self.index.add(self.data)
        else:
            import cv2

            params = (dict(algorithm=6, table_number=6, key_size=12, multi_probe_level=1) if self.binary
                      else dict(algorithm=1, trees=conf.flann_trees))
            self.data = np.ascontiguousarray(descriptors, dtype=np.uint8 if self.binary else np.float32)  # no copy if already so
            cv2.setRNGSeed(conf.seed)  # its trees draw from OpenCV's per-thread RNG: the same index whatever ran before
            self.index = cv2.flann_Index(self.data, params)

    def knn(self, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(distances (n, k) float64 — L2 or Hamming, not squared —, indices (n, k) int64, -1 = none)."""
        k = min(k, self.n)
        if self.n == 0 or len(query) == 0 or k == 0:
            return np.zeros((len(query), 0)), np.zeros((len(query), 0), np.int64)
        if self.screen is not None:
            return self.screen.knn(query, k, self.rows)
        if self.torch_search is not None:
            return self.torch_search.knn(query, k, self.rows)
        if self.conf.matcher != "flann":
            dist, idx = self.index.search(np.ascontiguousarray(query), k)
            if not self.binary:
                return exact_l2_neighbours(query, self.data, idx.astype(np.int64))
            return dist.astype(np.float64), idx.astype(np.int64)
        idx, dist = self.index.knnSearch(np.ascontiguousarray(query, dtype=np.uint8 if self.binary else np.float32), k,
                                         params=dict(checks=self.conf.flann_checks))
        dist = dist.astype(np.float64)
        if not self.binary:
            dist = np.sqrt(np.maximum(dist, 0.0))  # cv2 FLANN L2 returns squared distances
        return dist, idx.astype(np.int64)


def shared_searches(descriptors: np.ndarray, conf: LocalizeConf) -> tuple[Any, Any]:
    """The searches that a texture's top-k matchers share (built once per texture): (the
    bfloat16 screen, the torch search), either None where the back end is another."""
    screen = BF16Screen(descriptors) if uses_bf16_screen(conf, descriptors) else None
    # a top k under SMALL_MAP_ROWS rows resolves to torch; a bigger one's matcher to faiss
    torch_search = TorchSearch(descriptors) if screen is None and backend_name(conf, descriptors, 0) == "torch" else None
    return screen, torch_search
