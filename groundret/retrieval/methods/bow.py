"""The Bag-of-Words baseline (``retrieve --method bow``): see ``groundret.retrieval.bow``.

``--bow-tuned FILE`` takes each texture's best feature type and n from a ``sweep-bow``
result (tuned on the training sequences); textures the file does not cover use the flags.

``--bow-soft M`` (soft assignment to the M nearest words) and ``--bow-geo-weight G`` (the
angle-vote re-ranking) turn on the improved BoW of ``groundret.retrieval.bow_geometric``; at
their defaults (1 and 0) the retrievals are plain BoW, bit for bit. A tuned file may set them too.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from groundret.data.dataset import ImageSequence, Texture
from groundret.errors import InputError

if TYPE_CHECKING:
    from groundret.models.local_features import FeatureSet
    from groundret.retrieval.bow import BowConf
    from groundret.retrieval.bow_geometric import GeoConf


@dataclass(frozen=True)
class Options:
    """The ``--bow-*`` options (``arg``: the option's argparse name) and the shared ``--seed``."""

    feature: str = field(default="sift", metadata={"arg": "bow_feature"})
    keypoints: int = field(default=1000, metadata={"arg": "bow_keypoints"})
    vocab_size: int = field(default=10_000, metadata={"arg": "bow_vocab_size"})
    branching: int = field(default=10, metadata={"arg": "bow_branching"})
    tuned: Path | None = field(default=None, metadata={"arg": "bow_tuned"})  # a sweep.json
    seed: int = 0
    soft: int = field(default=1, metadata={"arg": "bow_soft"})
    sigma: float = field(default=1.0, metadata={"arg": "bow_sigma"})
    geo_weight: float = field(default=0.0, metadata={"arg": "bow_geo_weight"})
    geo_candidates: int = field(default=0, metadata={"arg": "bow_geo_candidates"})

GEO_KEYS = ("soft", "geo_weight")  # the improved-BoW settings a tuned file may hold


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bow-feature", default=Options.feature,
                        help="local feature type: sift, akaze, orb, brisk, latch, brief (default sift)")
    parser.add_argument("--bow-keypoints", type=int, default=Options.keypoints, metavar="N",
                        help="the N strongest keypoints per image (default 1000)")
    parser.add_argument("--bow-vocab-size", type=int, default=Options.vocab_size, metavar="W",
                        help="vocabulary words (hierarchical k-means leaves; default 10000)")
    parser.add_argument("--bow-branching", type=int, default=Options.branching, metavar="B",
                        help="vocabulary tree branching factor (default 10)")
    parser.add_argument("--bow-tuned", type=Path, default=None, metavar="FILE",
                        help="sweep-bow result (sweep.json): use each texture's best feature and N")
    parser.add_argument("--bow-soft", type=int, default=Options.soft, metavar="M",
                        help="improved BoW: soft-assign each descriptor to its M nearest words (default 1: hard)")
    parser.add_argument("--bow-sigma", type=float, default=Options.sigma, metavar="S",
                        help="soft assignment's Gaussian width, times the median nearest-word distance (default 1)")
    parser.add_argument("--bow-geo-weight", type=float, default=Options.geo_weight, metavar="G",
                        help="improved BoW: re-rank by cosine + G x the peak of the keypoint-angle vote (default 0: off)")
    parser.add_argument("--bow-geo-candidates", type=int, default=Options.geo_candidates, metavar="C",
                        help="references re-ranked by the angle vote (default 0: 3 k)")


def base_conf(options: Options) -> BowConf:
    from groundret.retrieval.bow import BowConf

    return BowConf(feature=options.feature, keypoints=int(options.keypoints), vocab_size=int(options.vocab_size),
                   branching=int(options.branching), seed=int(options.seed or 0)).check()


def read_tuned(path: Path) -> dict[str, dict]:
    """{texture: {"feature": str, "keypoints": int}} from a sweep-bow JSON file."""
    try:
        obj = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(path, "tuned BoW settings file not found (make one with groundret sweep-bow)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read ({exc})") from None
    except json.JSONDecodeError as exc:
        raise InputError(path, f"invalid JSON ({exc.msg})", line=exc.lineno) from None
    best = obj.get("best") if isinstance(obj, dict) else None
    if not isinstance(best, dict):
        raise InputError(path, "not a sweep-bow result: no \"best\" object")
    out = {}
    for tex, setting in best.items():
        if not (isinstance(setting, dict) and isinstance(setting.get("feature"), str)
                and isinstance(setting.get("keypoints"), int) and setting["keypoints"] > 0):
            raise InputError(path, f"\"best\".{tex} must hold a feature name and a positive keypoints count")
        out[tex] = {"feature": setting["feature"], "keypoints": setting["keypoints"]}
        for key in GEO_KEYS:
            if key in setting:
                if not isinstance(setting[key], (int, float)) or setting[key] < 0:
                    raise InputError(path, f"\"best\".{tex}.{key} must be a non-negative number")
                out[tex][key] = setting[key]
    return out


def geo_conf(options: Options, tuned: dict | None = None) -> "GeoConf":
    """The improved-BoW settings: the flags, overridden by a tuned file's ``soft``/``geo_weight``."""
    from groundret.retrieval.bow_geometric import GeoConf

    tuned = tuned or {}
    return GeoConf(soft=int(tuned.get("soft", options.soft)), sigma=float(options.sigma),
                   geo_weight=float(tuned.get("geo_weight", options.geo_weight)),
                   candidates=int(options.geo_candidates)).check()


def texture_confs(texture: Texture, options: Options) -> "tuple[BowConf, GeoConf]":
    """(BowConf, GeoConf) of a texture: the flags, or its tuned setting."""
    conf = base_conf(options)
    tuned_file = options.tuned
    setting: dict = {}
    if tuned_file is not None:
        tuned = read_tuned(tuned_file)
        if texture.name in tuned:
            setting = tuned[texture.name]
            conf = replace(conf, feature=setting["feature"], keypoints=setting["keypoints"]).check()
        else:
            print(f"groundret: warning: {tuned_file} has no setting for texture {texture.name}; using "
                  f"{conf.feature} n={conf.keypoints}", file=sys.stderr)
    return conf, geo_conf(options, setting)


def describe(options: Options) -> dict:
    conf = base_conf(options)
    out = {"bow": asdict(conf)}
    geo = geo_conf(options)
    if geo.active:  # plain BoW's sidecar stays as it was
        out["bow_improved"] = asdict(geo)
    if options.tuned is not None:
        out["bow_tuned"] = str(options.tuned)
        out["bow_tuned_settings"] = read_tuned(options.tuned)
    return out


def options_from_meta(meta: dict) -> Options:
    """The ``Options`` a RETRIEVALS sidecar records (``describe``'s output); the fields it does
    not name keep their defaults."""
    names = {f.name for f in fields(Options)}
    given = {k: v for k, v in dict(meta.get("bow") or {}).items() if k in names}
    if meta.get("bow_tuned"):
        given["tuned"] = Path(meta["bow_tuned"])
    improved = dict(meta.get("bow_improved") or {})
    for key, name in (("soft", "soft"), ("sigma", "sigma"), ("geo_weight", "geo_weight"), ("candidates", "geo_candidates")):
        if key in improved:
            given[name] = improved[key]
    return Options(**given)


class BoW:
    """Bag-of-Words with one set of options: ``encode_references(texture)`` (the vocabulary and
    the references' TF-IDF rows, cached) and ``encode_queries(texture, paths or images)`` (the
    queries' local features), as ``dml.DML``."""

    def __init__(self, options: Options | None = None) -> None:
        self.options = options or Options()
        self._confs: dict[str, tuple] = {}  # a floor's (BowConf, GeoConf): its tuned file read and warned about once

    def confs(self, texture: Texture) -> "tuple[BowConf, GeoConf]":
        if texture.name not in self._confs:
            self._confs[texture.name] = texture_confs(texture, self.options)
        return self._confs[texture.name]

    def encode_references(self, texture: Texture) -> "BowReferences":
        from groundret.retrieval import bow, bow_geometric

        conf, geo = self.confs(texture)
        if geo.active:
            return BowReferences(bow_geometric.build_geo_index(texture, conf, geo), True)
        return BowReferences(bow.build_index(texture, conf), False)

    def encode_queries(self, texture: Texture, queries: Sequence[str] | np.ndarray) -> "FeatureSet":
        """The local features of ``queries`` (image paths of ``texture``, through the cache, or
        (Q, H, W) uint8 gray images), extracted as the references' (strongest first)."""
        from groundret.models.local_features import extract_images, texture_features

        conf = self.confs(texture)[0].extraction()
        if not isinstance(queries, np.ndarray):
            return texture_features(texture, [str(q) for q in queries], conf)
        return extract_images(lambda i: queries[int(i)], [str(i) for i in range(len(queries))], conf, threads=1)


class BowReferences:
    """A floor's BoW index: ``search(features, k)`` as ``dml.References``; ``distances(a, b)``
    is 1 - the cosine of the references' TF-IDF rows."""

    def __init__(self, index, geometric: bool) -> None:
        self.index, self.geometric = index, geometric

    def __len__(self) -> int:
        return int(self.index.refs.shape[0])

    def search(self, fs: "FeatureSet", k: int) -> tuple[np.ndarray, np.ndarray]:
        found = self.index.search(fs, k) if self.geometric else self.index.search(self.index.vectors(fs), k)
        return np.asarray(found[0], np.float64), np.asarray(found[1], np.int64)

    def distances(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        a, b = np.asarray(a, np.int64).ravel(), np.asarray(b, np.int64).ravel()
        refs = self.index.refs
        return np.maximum(1.0 - np.asarray(refs[a].multiply(refs[b]).sum(axis=1), np.float64).ravel(), 0.0)


def retrieve_texture(texture: Texture, sequences: list[ImageSequence], k: int, options: Options) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    bow = BoW(options)
    refs = bow.encode_references(texture)
    return {seq.name: refs.search(bow.encode_queries(texture, list(seq.paths)), k) for seq in sequences}
