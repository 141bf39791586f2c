"""Bag-of-Words: vocabulary tree, TF-IDF + inverted index against literal loops, real SIFT on tiny data."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import sparse

from groundret.retrieval import bow
from groundret.retrieval.bow import BowConf, Vocabulary, tfidf, train_vocabulary
from groundret.models.local_features import Extractor, FeatureConf, available_features


def _literal_descent(vocab: Vocabulary, x: np.ndarray) -> int:
    node = 0
    for ch, ce in zip(vocab.children, vocab.centroids):
        best, best_d = -1, np.inf
        for c in ch[node]:
            if c < 0:
                continue
            d = float(np.sum((x - ce[c]) ** 2))
            if d < best_d:
                best, best_d = c, d
        node = best
    return node


@pytest.mark.parametrize("feature,dim", [("sift", 128), ("orb", 32)])
def test_quantize_equals_literal_tree_descent(feature, dim):
    rng = np.random.default_rng(0)
    if feature == "sift":
        desc = (rng.random((600, dim)) * 50).astype(np.float32)
    else:
        desc = rng.integers(0, 256, (600, dim), dtype=np.uint8)
    conf = BowConf(feature=feature, vocab_size=60, branching=4)
    assert conf.levels() == [4, 4, 4]
    vocab = train_vocabulary(desc, conf)
    assert 2 <= vocab.size <= 64
    words = vocab.quantize(desc)
    x = bow.as_float(desc, feature != "sift")
    assert all(words[i] == _literal_descent(vocab, x[i]) for i in range(0, 600, 7))
    # Round trip through the cache arrays.
    again = Vocabulary.from_arrays(vocab.to_arrays())
    assert np.array_equal(again.quantize(desc[:50]), words[:50])


def test_levels_reach_the_vocabulary_size():
    assert BowConf(vocab_size=10_000, branching=10).levels() == [10, 10, 10, 10]
    assert BowConf(vocab_size=5000, branching=10).levels() == [10, 10, 10, 5]
    assert BowConf(vocab_size=100, branching=10).levels() == [10, 10]


def test_tfidf_scores_equal_literal_cosine():
    rng = np.random.default_rng(1)
    counts = sparse.csr_matrix(rng.poisson(0.3, (7, 20)).astype(float))
    df = np.bincount(counts.indices, minlength=20)
    idf = np.where(df > 0, np.log(7 / np.maximum(df, 1)), 0.0)
    v = tfidf(counts, idf).toarray()
    dense = counts.toarray()
    for i in range(7):
        tf = dense[i] / max(dense[i].sum(), 1)
        w = tf * idf
        n = np.linalg.norm(w)
        assert np.allclose(v[i], w / n if n > 0 else w)
    refs = tfidf(counts, idf)
    index = bow.BowIndex(None, idf, refs, refs.T.tocsr(), BowConf())
    q = tfidf(sparse.csr_matrix(rng.poisson(0.3, (3, 20)).astype(float)), idf)
    dist, idx = index.search(q, 4)
    scores = q.toarray() @ v.T
    for i in range(3):
        want = sorted(range(7), key=lambda r: (-scores[i, r], r))[:4]
        assert idx[i].tolist() == want
        assert np.allclose(dist[i], 1 - scores[i, want])


def test_orb_cap_does_not_cut_before_response_selection():
    rng = np.random.default_rng(0)
    import cv2

    img = cv2.GaussianBlur((rng.random((240, 320)) * 255).astype(np.uint8), (0, 0), 1.5)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)
    kps, _ = Extractor(FeatureConf("orb", 2000))(img)
    assert len(kps) > 500  # ORB's own default cap is 500
    assert np.all(np.diff(kps[:, 2]) <= 0)  # strongest first
    small, _ = Extractor(FeatureConf("orb", 100))(img)
    assert np.allclose(small[:, 2], kps[:100, 2])  # the top 100 are a prefix of the top 2000


def test_all_six_features_or_a_clear_message():
    from groundret.errors import InputError
    from groundret.models.local_features import check_feature

    for name in ("sift", "akaze", "orb", "brisk", "latch", "brief"):
        if name in available_features():
            check_feature(name)
        else:
            with pytest.raises(InputError, match="opencv-contrib-python-headless"):
                check_feature(name)


def _score(data, options, method):
    from groundret.data.dataset import load_dataset
    from groundret.metrics import score_texture
    from groundret.retrieval.methods.registry import load_method
    from groundret.geometry.overlap import overlap_matrix

    ds = load_dataset(data)
    m = load_method(method)
    out = {}
    for tex in ds.textures.values():
        seqs = [tex.sequences[n] for n in tex.test_sequences]
        found = m.retrieve_texture(tex, seqs, 3, m.Options(**options))
        s = seqs[0]
        truth = overlap_matrix(s.poses, tex.database.poses, tex.image_size)
        dist, idx = found[s.name]
        assert np.all(np.diff(dist, axis=1) >= 0)  # (distances, indices), best first
        out[tex.name] = score_texture(truth, idx, 3)
    return out


def test_bow_beats_random_on_tiny(tiny_data):
    b = _score(tiny_data, {"feature": "sift", "keypoints": 300, "vocab_size": 1000, "branching": 10, "tuned": None, "seed": 0}, "bow")
    r = _score(tiny_data, {"seed": 0}, "random")
    mean = lambda s, x: np.mean([t["recall"][x] for t in s.values() if t["recall"][x] is not None])  # noqa: E731
    for x in ("0", "20", "40"):
        assert mean(b, x) > mean(r, x) + 0.15, (x, mean(b, x), mean(r, x))
    assert sum(t["failures"] for t in b.values()) < sum(t["failures"] for t in r.values())


def test_vocabulary_is_cached_by_everything_that_made_it(tiny_data):
    from groundret.cache import cache_root
    from groundret.data.dataset import load_dataset

    tex = load_dataset(tiny_data, ["wood"]).textures["wood"]
    folder = cache_root() / "bow-vocabulary"
    count = lambda: len(list(folder.glob("*.npz"))) if folder.exists() else 0  # noqa: E731
    before = count()
    conf = BowConf(feature="orb", keypoints=200, vocab_size=211)
    v1 = bow.texture_vocabulary(tex, conf)
    assert count() == before + 1
    v2 = bow.texture_vocabulary(tex, conf)
    bow.texture_vocabulary(tex, BowConf(feature="orb", keypoints=100, vocab_size=211))  # n does not change it
    assert count() == before + 1
    assert all(np.array_equal(a, b) for a, b in zip(v1.centroids, v2.centroids))
    bow.texture_vocabulary(tex, BowConf(feature="orb", keypoints=200, vocab_size=311))
    assert count() == before + 2


def test_tuned_file_errors(tmp_path):
    from groundret.errors import InputError
    from groundret.retrieval.methods.bow import read_tuned

    bad = tmp_path / "sweep.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="invalid JSON"):
        read_tuned(bad)
    bad.write_text('{"best": {"wood": {"feature": "sift"}}}')
    with pytest.raises(InputError, match="keypoints"):
        read_tuned(bad)
    with pytest.raises(InputError, match="not found"):
        read_tuned(tmp_path / "missing.json")
