"""The learned local descriptor (feature type ``learned``): the cnn family's dense descriptors,
read at the SIFT detector's keypoints.

What SIFT loses on a blurred or dim image of fine-grained ground is its *description*: its
gradient histograms change when the grains smear or drown in noise, while its detector still
finds the coarse blobs (keypoints kept by octave of size, ``FeatureConf.select``). The cnn
family's trunk (``groundret.models.dense_cnn``) was trained for exactly that: an InfoNCE over
the descriptors of corresponding ground points of overlapping images, the correspondences
given to the pixel by the poses, with the queries turned, blurred, dimmed and noised. Its C4
read-out does not change when the image turns, so the SIFT keypoint's own angle still gives the
voting its orientation, and the SIFT detector's sub-pixel positions keep the pose as accurate
as SIFT's. The detector is not learned: on a floor seen from one height there is one scale, and
the difference-of-Gaussians peaks at the coarse octaves are the ones a blur leaves in place.

``LearnedDescriptor`` has the two methods of an OpenCV descriptor that ``local_features``
calls (``descriptorSize``, ``compute``), so that the matching, voting and RANSAC path is the
one of every other feature type.
"""
from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import numpy as np

from groundret.errors import InputError

SHIPPED_MODELS = Path(__file__).resolve().parents[2] / "assets" / "models"
# The trunk of the shipped model for every floor (the retrieval default's, without its
# compact projection, which the descriptor does not use).
DEFAULT_DESCRIPTOR_MODEL = "dml_general.pt"
# The trunk's stride: descriptor cell j is centred on input pixel 4 j (5x5 / 2 pad 2, then 3x3 / 2 pad 1).
STRIDE = 4


def descriptor_model_path(model: str) -> Path:
    """The checkpoint of a learned descriptor: ``model`` ("" for the shipped one)."""
    return Path(model) if model else SHIPPED_MODELS / DEFAULT_DESCRIPTOR_MODEL


@functools.lru_cache(maxsize=4)
def _trunk(path: str, mtime_ns: int) -> tuple[Any, Any]:
    """(the model for every floor, its dense network) of a cnn checkpoint; keyed by its mtime so a
    retrained file is read again."""
    from groundret.models.checkpoint_file import read_checkpoint
    from groundret.models.dense_cnn import DENSE_MODELS, SHARED, DenseModel

    raw = read_checkpoint(path)
    config = raw["config"]
    if config.get("backbone") not in DENSE_MODELS or SHARED not in config.get("heads", ()):
        raise InputError(Path(path), "a learned local descriptor needs a cnn-family model for every floor "
                                     "(groundret train DATA, or the shipped one)")
    model = DenseModel.from_state(config, raw.get("model", {}), Path(path)).eval()
    return model, model.nets[SHARED]


def load_trunk(model: str) -> tuple[Any, Any]:
    path = descriptor_model_path(model)
    if not path.is_file():
        raise InputError(path, "learned descriptor model not found")
    return _trunk(str(path), path.stat().st_mtime_ns)


def descriptor_digest(model: str) -> str:
    """The checkpoint's file digest (part of every feature cache key of the learned type), read
    once per file version (path, size, mtime): a key is made for every reference a viewer extracts."""
    path = descriptor_model_path(model)
    if not path.is_file():
        raise InputError(path, "learned descriptor model not found")
    stat = path.stat()
    return _digest(str(path), stat.st_size, stat.st_mtime_ns)


@functools.lru_cache(maxsize=4)
def _digest(path: str, size: int, mtime_ns: int) -> str:
    from groundret.cache import file_digest

    return file_digest(path)


def sample_grid(dense: Any, uv: np.ndarray) -> np.ndarray:
    """Bilinear reads of a descriptor grid.

    Args:
        dense: (dim, h, w) torch tensor, cell (j, i) centred on input pixel (STRIDE i, STRIDE j).
        uv: (n, 2) input-pixel positions (pixel centres at integers, OpenCV's convention).

    Returns:
        (n, dim) float32, each row L2-normalised; empty input gives (0, dim).
    """
    import torch
    import torch.nn.functional as F

    dim, h, w = dense.shape
    if len(uv) == 0:
        return np.zeros((0, dim), np.float32)
    cells = torch.as_tensor(np.asarray(uv, np.float32) / STRIDE)
    norm = torch.stack([2 * cells[:, 0] / max(w - 1, 1) - 1, 2 * cells[:, 1] / max(h - 1, 1) - 1], -1)
    out = F.grid_sample(dense[None], norm.view(1, 1, -1, 2), mode="bilinear", padding_mode="border",
                        align_corners=True)[0, :, 0].T                           # (n, dim)
    return F.normalize(out, dim=1).numpy().astype(np.float32)


class LearnedDescriptor:
    """An OpenCV-like descriptor extractor over a cnn model's dense grid. Not thread-safe (one per
    worker, as OpenCV's); the network is loaded once per process and shared.

    ``compute(image, keypoints)``: (H, W) uint8 and cv2.KeyPoint list -> (keypoints, (n, dim)
    float32). The image is read at the model's input size for its size (``input_size_for``),
    as the model embeds it for retrieval.
    """

    def __init__(self, model: str = "") -> None:
        self.model = model
        self._dim = None

    def _nets(self) -> tuple[Any, Any]:
        return load_trunk(self.model)

    def descriptorSize(self) -> int:  # noqa: N802 (OpenCV's name)
        if self._dim is None:
            self._dim = int(self._nets()[0].conf.dim)
        return self._dim

    def dense(self, image: np.ndarray) -> tuple[Any, float]:
        """(dim, h, w) descriptors of an (H, W) uint8 image, and the input pixels per image pixel."""
        import cv2
        import torch

        model, net = self._nets()
        h, w = image.shape[:2]
        iw, ih = model.input_size_for((w, h))
        small = image if (iw, ih) == (w, h) else cv2.resize(image, (iw, ih), interpolation=cv2.INTER_AREA)
        x = torch.from_numpy(np.ascontiguousarray(small, np.float32) / 255.0)[None, None]
        with torch.inference_mode():
            d = net.dense(x)[0]
        return d, iw / float(w)

    def compute(self, image: np.ndarray, keypoints: list) -> tuple[list, np.ndarray]:
        if not keypoints:
            return keypoints, np.zeros((0, self.descriptorSize()), np.float32)
        d, scale = self.dense(image)
        pts = np.array([k.pt for k in keypoints], np.float64)
        # pixel centres: image pixel c -> input pixel (c + 0.5) * scale - 0.5
        uv = (pts + 0.5) * scale - 0.5
        return keypoints, sample_grid(d, uv)
