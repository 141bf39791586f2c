"""The learned local feature (feature type ``learned``): the cnn family's dense descriptors, read
on a grid of keypoints.

On a blurred or dim image of fine-grained ground SIFT loses both halves of a feature: its
gradient histograms change when the grains smear or drown in noise, and its difference-of-
Gaussians extrema move, vanish or come from the noise, so a query and its reference no longer
share keypoints. The cnn family's trunk (``groundret.models.dense_cnn``) was trained for exactly
that: an InfoNCE over the descriptors of corresponding ground points of overlapping images, the
correspondences given to the pixel by the poses, with the queries turned, blurred, dimmed and
noised. Its C4 read-out does not change when the image turns. ``GridDetector`` reads it at the
centre of every cell of the trunk's grid (``STRIDE`` input pixels apart; at most 48 x 36 cells,
since images are read at most ``MAX_INPUT_WIDTH`` wide), so a keypoint needs no extremum. A grid
point's true match lies between the map's grid points, up to half a step off: the localization
moves each match's query position to the peak of a parabola through the similarities at the
point and its grid neighbours (``pose_estimation.subcell``), and RANSAC's inlier threshold is at
least ``GRID_INLIER`` steps (``localization.conf``).

``GridDetector`` (``detect``) and ``LearnedDescriptor`` (``descriptorSize``, ``compute``) have the
methods of an OpenCV detector and descriptor that ``local_features`` calls, so that the
matching, voting and RANSAC path is the one of every other feature type; ``sift+learned`` runs
SIFT's tries first and this feature's only where they find no pose or a weak one.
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


def grid_layout(model: str, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, float]:
    """The learned feature's keypoint grid on images of ``image_size`` (W, H): one point at the
    centre of every cell of the trunk's descriptor grid, as ``LearnedDescriptor`` reads it.

    Returns:
        xs (nx,), ys (ny,) float64 pixel-centre coordinates, and the spacing in pixels.
    """
    net_model, _ = load_trunk(model)
    w, h = int(image_size[0]), int(image_size[1])
    iw, ih = net_model.input_size_for((w, h))
    scale = iw / float(w)  # input pixels per image pixel, as LearnedDescriptor.dense reads it
    # cell i is centred on input pixel STRIDE i: image pixel (STRIDE i + 0.5) / scale - 0.5
    xs = (STRIDE * np.arange((iw + STRIDE - 1) // STRIDE) + 0.5) / scale - 0.5
    ys = (STRIDE * np.arange((ih + STRIDE - 1) // STRIDE) + 0.5) / scale - 0.5
    return xs[xs <= w - 1], ys[ys <= h - 1], STRIDE / scale


class GridDetector:
    """Keypoints of the learned feature: the centres of the trunk's descriptor cells
    (``grid_layout``), ranked by how well they are localized and oriented by the image around
    them, not found by a difference of Gaussians.

    A blur or a dim, noisy exposure moves, drops or invents the fine extrema a scale-space detector
    keys on; a grid needs none, and the learned descriptor, read at every one of its points, does
    the matching. Each point's ``response`` is the smaller eigenvalue of the structure tensor of
    the image smoothed by ``sigma`` (``cv2.cornerMinEigenVal``: large where the intensity changes
    in two directions, so a match there fixes both coordinates); its ``angle`` is the direction of
    the intensity centroid of a disc of ``radius`` pixels (ORB's orientation), which turns with
    the image, for the voting's orientation bins. ``detect(image, mask)``: (H, W) uint8 ->
    cv2.KeyPoint list, OpenCV's pixel-centre coordinates; a detector in the sense that
    ``local_features.Extractor`` calls.
    """

    def __init__(self, model: str = "", sigma: float = 1.5, radius: int = 8) -> None:
        self.model, self.sigma, self.radius = model, float(sigma), int(radius)

    def detect(self, image: np.ndarray, mask: Any = None) -> list:
        import cv2

        h, w = image.shape[:2]
        if h < 2 * STRIDE or w < 2 * STRIDE:
            return []
        xs, ys, step = grid_layout(self.model, (w, h))
        smooth = cv2.GaussianBlur(np.asarray(image, np.float32), (0, 0), self.sigma)
        response = cv2.cornerMinEigenVal(smooth, blockSize=7, ksize=3)
        r = self.radius
        yy, xx = np.mgrid[-r:r + 1, -r:r + 1].astype(np.float32)
        disc = (xx * xx + yy * yy <= r * r).astype(np.float32)
        m10 = cv2.filter2D(smooth, cv2.CV_32F, xx * disc, borderType=cv2.BORDER_REFLECT)
        m01 = cv2.filter2D(smooth, cv2.CV_32F, yy * disc, borderType=cv2.BORDER_REFLECT)
        gx, gy = np.meshgrid(xs, ys)
        gx, gy = gx.ravel(), gy.ravel()
        ix, iy = np.rint(gx).astype(np.int64), np.rint(gy).astype(np.int64)
        angle = np.degrees(np.arctan2(m01[iy, ix], m10[iy, ix])) % 360.0
        size = float(max(2 * r, step))
        return [cv2.KeyPoint(float(x), float(y), size, float(a), float(v))
                for x, y, a, v in zip(gx, gy, angle, response[iy, ix])]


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
