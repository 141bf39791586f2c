"""Training pairs: thresholds, balance, reproducibility, counts per texture."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from groundret.data.dataset import ImageSequence, Texture
from groundret.data.pose_files import PoseList
from groundret.geometry.overlap import overlap_matrix
from groundret.training.pairs import POSITIVE_MIN_OVERLAP, texture_pairs

SIZE = (100, 75)


def grid_texture(name: str = "t", n_train: int = 60, seed: int = 0) -> Texture:
    xs, ys = np.meshgrid(np.arange(0, 800, 70.0), np.arange(0, 600, 55.0))
    refs = np.stack([np.array([[1, 0, x], [0, 1, y], [0, 0, 1.0]]) for x, y in zip(xs.ravel(), ys.ravel())])
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(n_train):
        t = rng.uniform(-np.pi, np.pi)
        c, s = np.cos(t), np.sin(t)
        poses.append(np.array([[c, -s, rng.uniform(0, 800)], [s, c, rng.uniform(0, 600)], [0, 0, 1.0]]))
    train = ImageSequence("train_a", tuple(f"train_a/{i}.png" for i in range(n_train)), np.stack(poses), is_test=False)
    test = ImageSequence("test", ("test/0.png",), np.eye(3)[None], is_test=True)
    db = PoseList(tuple(f"database/{i}.png" for i in range(len(refs))), refs)
    return Texture(name, Path("/nonexistent"), db, {"train_a": train, "test": test}, 1.0, SIZE)


def test_thresholds_balance_and_truth():
    tex = grid_texture()
    ps = texture_pairs(tex, seed=3)
    assert ps.positives > 50 and ps.positives == ps.negatives == len(ps) // 2
    assert np.all((ps.overlap >= POSITIVE_MIN_OVERLAP) | (ps.overlap == 0))
    # Every pair's overlap is the true one, recomputed independently.
    index = {p: i for i, p in enumerate(tex.sequences["train_a"].paths)}
    full = overlap_matrix(tex.sequences["train_a"].poses, tex.database.poses, SIZE).toarray()
    truth = full[[index[p] for p in ps.query_paths], ps.reference_index]
    np.testing.assert_allclose(ps.overlap, truth)
    # Every pair above the threshold is a positive; test images are never used.
    assert ps.positives == int((full >= POSITIVE_MIN_OVERLAP).sum())
    assert not any(p.startswith("test/") for p in ps.query_paths)


def test_shuffled_and_reproducible():
    tex = grid_texture()
    a, b, c = texture_pairs(tex, seed=1), texture_pairs(tex, seed=1), texture_pairs(tex, seed=2)
    assert np.array_equal(a.reference_index, b.reference_index) and list(a.query_paths) == list(b.query_paths)
    assert not np.array_equal(a.reference_index, c.reference_index)
    labels = (a.overlap > 0).astype(int)
    assert 0 < labels[: len(labels) // 2].mean() < 1  # positives and negatives interleaved


def test_no_training_images_gives_no_pairs():
    tex = grid_texture(n_train=1)
    empty = Texture(tex.name, tex.root, tex.database, {"test": tex.sequences["test"]}, 1.0, SIZE)
    assert len(texture_pairs(empty)) == 0
