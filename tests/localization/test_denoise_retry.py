"""The dim-light retry, the default (``retry_normalize=flatten,denoise``): a query that neither its
first detection nor its flattened one localizes is tried once more, smoothed by a Gaussian first."""
from __future__ import annotations

import json

import numpy as np

from groundret.localization.conf import LocalizeConf


def test_retries_are_tried_in_the_order_given_after_the_detection_itself():
    assert [f.normalize for f in LocalizeConf().query_features()] == ["stretch", "flatten", "denoise"]
    assert [f.normalize for f in LocalizeConf(retry_normalize="flatten").query_features()] == ["stretch", "flatten"]
    assert [f.normalize for f in LocalizeConf(retry_normalize="none").query_features()] == ["stretch"]
    # the detection's own normalization and repeats are not tried twice
    assert [f.normalize for f in LocalizeConf(retry_normalize="stretch,denoise,denoise").query_features()] == \
        ["stretch", "denoise"]


def test_denoise_recovers_the_texture_under_sensor_noise(tiny_data):
    """A tiny floor's image at a tenth of the light with shot and read noise: the image the
    detector sees under ``denoise`` is closer to the clean one's than under ``flatten``."""
    import cv2

    from groundret.models.local_features import normalized

    clean = cv2.imread(str(sorted((tiny_data / "wood" / "database").glob("*.png"))[0]), cv2.IMREAD_GRAYSCALE)
    rng = np.random.default_rng(0)
    electrons = rng.poisson(clean.astype(np.float64) * 0.1 * 16.0) / 16.0
    dim = np.clip(np.round(electrons + rng.normal(0, 1.5, clean.shape)), 0, 255).astype(np.uint8)
    target = normalized(clean, "denoise").astype(float)

    def corr(a: np.ndarray) -> float:
        return float(np.corrcoef(a.astype(float).ravel(), target.ravel())[0, 1])

    assert corr(normalized(dim, "denoise")) > corr(normalized(dim, "flatten")) + 0.1, \
        (corr(normalized(dim, "denoise")), corr(normalized(dim, "flatten")))


def test_the_denoise_retry_keeps_every_query_localized_before(run_cli, tiny_data, tmp_path):
    """On tiny's dimmed test frames (``groundret stress``): every query the default retries
    localize is still localized with the denoise retry after them (it runs only where a
    candidate set's earlier tries found no pose); none is lost."""
    stressed = tmp_path / "stressed"
    assert run_cli("groundret", "stress", tiny_data, "--out", stressed, "--textures", "wood,concrete").code == 0
    rows = {}
    for retry in ("flatten", "flatten,denoise"):
        out = tmp_path / retry.replace(",", "_")
        res = run_cli("groundret", "localize", stressed, "--all", "--sequence", "stress_dark",
                      "--set", f"retry_normalize={retry}", "--out", out)
        assert res.code == 0, res.stderr
        assert json.loads((out / "localization.json").read_text())["conf"]["retry_normalize"] == retry
        lines = (out / "poses.tsv").read_text().splitlines()[1:]
        rows[retry] = {tuple(ln.split("\t")[:3]): ln for ln in lines}
    before, after = rows["flatten"], rows["flatten,denoise"]
    assert before.keys() == after.keys() and len(before) > 0
    found = {q for q, ln in before.items() if ln.split("\t")[3] == "1"}
    assert found and found <= {q for q, ln in after.items() if ln.split("\t")[3] == "1"}
    assert all(after[q] == before[q] for q in found)  # the same pose, to the last digit: the retry never ran for them
    bad = run_cli("groundret", "localize", stressed, "--all", "--set", "retry_normalize=flatten,sharpen",
                  "--out", tmp_path / "bad")
    bad.assert_input_error("unknown retry normalization 'sharpen'")
    assert not (tmp_path / "bad").exists()
