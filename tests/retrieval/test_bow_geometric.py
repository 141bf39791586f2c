"""Improved BoW (``bow_geometric``): soft assignment against literal loops, the angle vote of a
rotated query on real SIFT of the tiny floors, empty inputs, and the method options."""
from __future__ import annotations

import json

import numpy as np
import pytest

from groundret.models.local_features import Extractor, FeatureConf, FeatureSet
from groundret.retrieval import bow_geometric as bg
from groundret.retrieval.bow import BowConf, train_vocabulary


def _literal_beam(vocab, x: np.ndarray, m: int, beam: int) -> list[tuple[int, float]]:
    """A plain-Python beam search: keep the ``beam`` nearest nodes per level, then the m nearest leaves."""
    nodes = [0]
    depth = len(vocab.children)
    for level in range(depth):
        scored = []
        for node in nodes:
            for c in vocab.children[level][node]:
                if c >= 0:
                    scored.append((float(np.sum((x - vocab.centroids[level][c].astype(np.float64)) ** 2)), int(c)))
        scored.sort()
        keep = max(m, beam) if level == depth - 1 else beam
        nodes = [c for _, c in scored[:keep]]
        last = scored[:keep]
    return [(c, d) for d, c in last[:m]]


def _rng_vocab(n=500, dim=16, seed=0):
    rng = np.random.default_rng(seed)
    desc = (rng.random((n, dim)) * 40).astype(np.float32)
    return desc, train_vocabulary(desc, BowConf(vocab_size=64, branching=4))


@pytest.mark.parametrize("m,beam", [(1, 1), (3, 3), (2, 4)])
def test_nearest_words_equal_a_literal_beam_search(m, beam):
    desc, vocab = _rng_vocab()
    words, d2 = bg.nearest_words(vocab, desc, m, beam)
    for i in range(0, len(desc), 9):
        want = _literal_beam(vocab, desc[i].astype(np.float64), m, beam)
        assert words[i, :len(want)].tolist() == [c for c, _ in want]
        assert np.allclose(d2[i, :len(want)], [d for _, d in want], rtol=1e-6, atol=1e-6)
    if (m, beam) == (1, 1):
        assert np.array_equal(words[:, 0], vocab.quantize(desc))  # greedy descent is plain BoW's quantizer


def test_soft_weights_and_counts_equal_a_literal_loop():
    desc, vocab = _rng_vocab(seed=1)
    kps = np.zeros((len(desc), 4), np.float32)
    kps[:, 3] = np.arange(len(desc)) % 360
    fs = FeatureSet(kps, desc, np.array([0, 200, 200, 500], np.int64))  # image 1 has no features
    geo, sigma2 = bg.GeoConf(soft=3, beam=3), 150.0
    counts, entries = bg.assign(vocab, fs, 1000, geo, sigma2)
    want = np.zeros((3, vocab.size))
    occurrences = {0: [], 1: [], 2: []}
    for img in range(3):
        for i in range(int(fs.offsets[img]), int(fs.offsets[img + 1])):
            near = _literal_beam(vocab, desc[i].astype(np.float64), 3, 3)
            g = [np.exp(-d / (2 * sigma2)) for _, d in near]
            for (c, _), w in zip(near, g):
                want[img, c] += w / sum(g)
                occurrences[img].append((c, float(kps[i, 3]), w / sum(g)))
    assert np.allclose(counts.toarray(), want)
    assert np.allclose(counts.toarray().sum(axis=1), [200, 0, 300])  # each descriptor shares out weight 1
    for img in range(3):
        a, b = entries.offsets[img], entries.offsets[img + 1]
        assert np.all(np.diff(entries.word[a:b]) >= 0)  # sorted by word
        got = sorted(zip(entries.word[a:b].tolist(), entries.angle[a:b].tolist(), entries.weight[a:b].round(9).tolist()))
        assert got == sorted((c, ang, round(w, 9)) for c, ang, w in occurrences[img])


def test_votes_sum_to_the_cosine():
    """Each shared word's pairs vote their share of the TF-IDF cosine: the histogram sums to it."""
    from groundret.retrieval.bow import tfidf

    desc, vocab = _rng_vocab(seed=2)
    rng = np.random.default_rng(3)
    kps = np.zeros((len(desc), 4), np.float32)
    kps[:, 3] = rng.random(len(desc)) * 360
    fs = FeatureSet(kps, desc, np.array([0, 100, 250, 500], np.int64))
    counts, entries = bg.assign(vocab, fs, 1000, bg.GeoConf(soft=2), 100.0)
    idf = rng.random(vocab.size) + 0.5
    e = bg.scale_entries(entries, counts, idf)
    v = tfidf(counts, idf)
    cos = (v @ v.T).toarray()
    hist = bg.angle_votes(e, 0, e, np.array([1, 2, 0]), 36, vocab.size)
    assert np.allclose(hist.sum(axis=1), [cos[0, 1], cos[0, 2], cos[0, 0]])


def _features(images: list[np.ndarray], n: int = 300) -> FeatureSet:
    ex = Extractor(FeatureConf("sift", n))
    ks, ds, off = [], [], [0]
    for im in images:
        k, d = ex(im)
        ks.append(k)
        ds.append(d)
        off.append(off[-1] + len(k))
    return FeatureSet(np.concatenate(ks), np.concatenate(ds), np.array(off, np.int64))


@pytest.mark.parametrize("angle", [90, 30, 200])
def test_a_rotated_query_votes_in_the_bin_of_its_angle(tiny_data, angle):
    """A reference image rotated counter-clockwise by ``angle`` (as displayed) is the query: the
    votes of the words it shares with the reference pile up in the bin of that angle
    (reference angle minus query angle, OpenCV's keypoint angles)."""
    import cv2

    from groundret.data.dataset import load_dataset

    tex = load_dataset(tiny_data, ["concrete"]).textures["concrete"]
    ref = tex.load_image(tex.database.paths[0])
    if angle == 90:
        query = np.rot90(ref).copy()  # exact: no interpolation
    else:
        h, w = ref.shape
        big = cv2.copyMakeBorder(ref, h // 2, h // 2, w // 2, w // 2, cv2.BORDER_REFLECT)
        rot = cv2.warpAffine(big, cv2.getRotationMatrix2D((big.shape[1] / 2, big.shape[0] / 2), angle, 1.0),
                             (big.shape[1], big.shape[0]), flags=cv2.INTER_LINEAR)
        query = rot[h // 2:h // 2 + h, w // 2:w // 2 + w].copy()
    fs = _features([ref, query])
    vocab = train_vocabulary(fs.descriptors, BowConf(vocab_size=300, branching=8))
    counts, entries = bg.assign(vocab, fs, 300, bg.GeoConf(soft=2), 1e4)
    bins = 36
    hist = bg.angle_votes(entries, 1, entries, np.array([0]), bins, vocab.size)[0]
    width = 360 / bins
    true_bin = int(angle // width) % bins
    # The true angle may sit on a bin edge: the peak window (two adjacent bins) holds it.
    window = (hist + np.roll(hist, -1)).argmax()
    assert true_bin in (window, (window + 1) % bins), (hist.round(3), true_bin)
    share = (hist[true_bin] + max(hist[true_bin - 1], hist[(true_bin + 1) % bins])) / hist.sum()
    assert share > 0.3, share  # uniform votes would put 2/36 there
    assert bg.peak(hist[None])[0] >= share * hist.sum() - 1e-12


def test_empty_inputs_give_empty_outputs(tiny_data):
    from groundret.data.dataset import load_dataset

    desc, vocab = _rng_vocab()
    words, d2 = bg.nearest_words(vocab, desc[:0], 3, 3)
    assert words.shape == (0, 3) and d2.shape == (0, 3)
    assert bg.soft_weights(d2, 1.0).shape == (0, 3)
    empty = FeatureSet(np.zeros((0, 4), np.float32), desc[:0], np.zeros(1, np.int64))
    counts, entries = bg.assign(vocab, empty, 100, bg.GeoConf(soft=3), 1.0)
    assert counts.shape == (0, vocab.size) and len(entries.word) == 0
    tex = load_dataset(tiny_data, ["wood"]).textures["wood"]
    conf, geo = BowConf(keypoints=200, vocab_size=200), bg.GeoConf(soft=3, geo_weight=1.0)
    index = bg.build_geo_index(tex, conf, geo)
    dist, idx = index.search(empty, 5)
    assert dist.shape == (0, 5) and idx.shape == (0, 5)
    dist, idx = bg.retrieve(tex, [], 5, conf, geo, index)
    assert idx.shape == (0, 5)
    # An image without a single keypoint still gets k references (all scores 0, ties by index).
    blank = FeatureSet(np.zeros((0, 4), np.float32), desc[:0].astype(np.float32)[:, :0].reshape(0, 128), np.zeros(2, np.int64))
    dist, idx = index.search(blank, 5)
    assert idx.tolist() == [[0, 1, 2, 3, 4]] and np.allclose(dist, 1.0)
    _, one = bg.assign(vocab, FeatureSet(np.zeros((0, 4), np.float32), desc[:0], np.zeros(2, np.int64)), 100, geo, 1.0)
    assert bg.angle_votes(one, 0, index.entries, np.zeros(0, np.int64), 36, vocab.size).shape == (0, 36)
    assert bg.angle_votes(one, 0, index.entries, np.arange(3), 36, vocab.size).tolist() == [[0.0] * 36] * 3


def test_improved_bow_through_the_method_and_a_tuned_file(tiny_data, tmp_path):
    from groundret.data.dataset import load_dataset
    from groundret.retrieval.methods import bow as method

    tex = load_dataset(tiny_data, ["carpet"]).textures["carpet"]
    seqs = [tex.sequences[n] for n in tex.test_sequences]
    base = {"keypoints": 200, "vocab_size": 300}
    plain = method.retrieve_texture(tex, seqs, 4, method.Options(**base))
    improved = method.retrieve_texture(tex, seqs, 4, method.Options(**base, soft=3, geo_weight=1.0))
    for s in seqs:
        assert improved[s.name][1].shape == plain[s.name][1].shape == (len(s), 4)
        assert np.all(np.diff(improved[s.name][0], axis=1) >= -1e-12)
    # soft assignment and geometric votes reach the search: other scores in every sequence
    assert all(not np.allclose(improved[s.name][0], plain[s.name][0]) for s in seqs)
    assert "bow_improved" not in method.describe(method.Options(**base))  # plain BoW's sidecar is unchanged
    tuned = tmp_path / "sweep.json"
    tuned.write_text(json.dumps({"best": {"carpet": {"feature": "sift", "keypoints": 200, "soft": 3, "geo_weight": 1.0}}}))
    via_file = method.retrieve_texture(tex, seqs, 4, method.Options(vocab_size=300, tuned=tuned))
    for s in seqs:
        assert np.array_equal(via_file[s.name][1], improved[s.name][1])


def test_bad_improved_options_are_input_errors(tmp_path):
    from groundret.errors import InputError
    from groundret.retrieval.methods import bow as method

    for bad in ({"soft": 0}, {"geo_weight": -1.0}, {"sigma": 0.0}):
        with pytest.raises(InputError):
            method.describe(method.Options(**bad))
    tuned = tmp_path / "sweep.json"
    tuned.write_text(json.dumps({"best": {"wood": {"feature": "sift", "keypoints": 100, "soft": "three"}}}))
    with pytest.raises(InputError, match="soft"):
        method.read_tuned(tuned)
