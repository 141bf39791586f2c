"""Descriptors projected onto their principal components (``descriptor_pca``), and the stage with them."""
from __future__ import annotations

import json

import numpy as np
import pytest

from groundret.errors import InputError
from groundret.localization.descriptor_pca import DescriptorProjection


def test_projection_keeps_the_leading_principal_axes():
    rng = np.random.default_rng(0)
    scales = np.array([9.0, 5.0, 3.0, 1.0, 0.5, 0.2])
    x = (rng.normal(size=(2000, 6)) * scales) @ np.linalg.qr(rng.normal(size=(6, 6)))[0].T + 40.0
    proj = DescriptorProjection.fit(x.astype(np.float32), 3)
    y = proj(x)
    assert y.shape == (2000, 3) and y.dtype == np.float32
    # Literal reference: the singular vectors of the centred data.
    centred = x - x.mean(axis=0)
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    ref = centred @ vt[:3].T
    for j in range(3):
        assert abs(np.corrcoef(y[:, j], ref[:, j])[0, 1]) == pytest.approx(1.0, abs=1e-6)
    assert np.var(y, axis=0) == pytest.approx(s[:3] ** 2 / 2000, rel=1e-4)
    cov = np.cov(y.T)
    assert np.allclose(cov - np.diag(np.diag(cov)), 0.0, atol=1e-2 * cov[0, 0])
    # Fitted twice on the same map: the same numbers (fixed sign).
    assert np.array_equal(DescriptorProjection.fit(x.astype(np.float32), 3)(x), y)


def test_empty_in_empty_out_and_bad_dims():
    proj = DescriptorProjection.fit(np.zeros((0, 128), np.float32), 8)
    assert proj(np.zeros((0, 128), np.float32)).shape == (0, 8)
    with pytest.raises(InputError):
        DescriptorProjection.fit(np.zeros((10, 4), np.float32), 5)
    with pytest.raises(InputError):
        DescriptorProjection.fit(np.zeros((10, 32), np.uint8), 8)


def test_the_stage_and_the_inspector_localize_with_projected_descriptors(tmp_path):
    """16-d descriptors of a 50-keypoint-a-reference map searched by a kd-tree, Micro-GPS style."""
    from groundret.data.dataset import load_texture
    from groundret.data.synth.generate import generate
    from groundret.formats import read_details
    from groundret.localization import localize as loc
    from groundret.localization.query_tries import Inspector

    data = tmp_path / "data"
    generate(data, preset="tiny", seed=0, textures=["concrete"], resolution=(320, 240))
    conf = {"mode": "all", "sequence": "test", "max_queries": 4, "descriptor_dims": 16, "map_keypoints": 150}
    for matcher in ("flann", "bf"):
        out = loc.main({**conf, "matcher": matcher}, data, tmp_path / matcher)
        rep = json.loads((out / "localization.json").read_text())["textures"]["concrete"]
        assert rep["successes"] == 4, (matcher, rep["failures"])
    # The inspector fits the same projection on the same map: the exact search gives the stage's poses
    # (flann's kd-trees are randomized, so only an exact matcher can be compared pose for pose).
    tex = load_texture(data / "concrete")
    inspector = Inspector(tex, {k: v for k, v in conf.items() if k not in ("mode", "sequence", "max_queries")})
    for (_, _, query), row in read_details(out / "details.tsv").items():
        assert np.allclose(inspector.explain(tex.load_image(query), None, query).pose, row.pose)
