"""Distance against overlap: per texture, the embedding distance of each query's candidates (from
RETRIEVALS.tsv) against their true overlap, and the same for pairs of references (distances from
``groundret.retrieval.methods.registry.TextureRetriever``), drawn as one image with the line the overlap loss wants,
``d = 1 - o``; a pixel of that image picks the nearest point (the viewer opens its pair).

Pure data and drawing: ``candidate_points``, ``reference_points``, ``draw_scatter``, ``pick``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from groundret.geometry.overlap import overlap_matrix

from groundviz.data import TextureView, ViewData

KINDS = ("query candidates", "reference pairs")
COLORS = ((0, 170, 255), (255, 140, 0))   # per kind
HIGHLIGHT = (255, 255, 255)
LINE_COLOR = (40, 230, 40)


@dataclass
class Points:
    """N points of one kind: ``overlap`` (N,), ``distance`` (N,), the pair ``a`` (query index into
    ``TextureView.queries``, or reference index) and ``b`` (reference index)."""

    kind: str
    overlap: np.ndarray
    distance: np.ndarray
    a: np.ndarray
    b: np.ndarray

    def __len__(self) -> int:
        return len(self.overlap)


def candidate_points(view: ViewData, method: str, texture: str) -> Points:
    """Every retrieved (query, candidate) of ``method`` with its distance and true overlap."""
    tv = view.texture(texture)
    ov, dist, a, b = [], [], [], []
    for i in range(len(tv.queries)):
        qv = view.query_view(method, texture, i)
        if qv is None or not len(qv.ranked):
            continue
        ov.append(qv.overlaps), dist.append(qv.distances), a.append(np.full(len(qv.ranked), i)), b.append(qv.ranked)
    cat = (lambda x, t: np.concatenate(x).astype(t) if x else np.zeros(0, t))  # noqa: E731
    return Points(KINDS[0], cat(ov, np.float64), cat(dist, np.float64), cat(a, np.int64), cat(b, np.int64))


def reference_pairs(tv: TextureView, max_pairs: int = 4000, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(a, b, overlap) of up to ``max_pairs`` reference pairs: half (or all) of those that overlap,
    the rest drawn at random among those that do not (seeded)."""
    poses, size = tv.texture.database.poses, tv.texture.image_size
    n = len(poses)
    m = overlap_matrix(poses, poses, size).tocoo()
    keep = m.row < m.col
    a, b, o = m.row[keep].astype(np.int64), m.col[keep].astype(np.int64), m.data[keep].astype(np.float64)
    rng = np.random.default_rng(seed)
    half = max_pairs // 2
    if len(a) > half:
        pick = np.sort(rng.choice(len(a), half, replace=False))
        a, b, o = a[pick], b[pick], o[pick]
    want = max_pairs - len(a)
    if n > 1 and want > 0:
        overlapping = set(zip(m.row.tolist(), m.col.tolist()))
        za, zb = rng.integers(0, n, 3 * want), rng.integers(0, n, 3 * want)
        free = [(x, y) for x, y in zip(za.tolist(), zb.tolist()) if x != y and (x, y) not in overlapping][:want]
        if free:
            fa, fb = np.array(free, np.int64).T
            a, b, o = np.concatenate([a, fa]), np.concatenate([b, fb]), np.concatenate([o, np.zeros(len(fa))])
    return a, b, o


def reference_points(tv: TextureView, distances, max_pairs: int = 4000, seed: int = 0) -> Points:
    """Reference pairs with their overlap and ``distances(a, b) -> (P,)`` (a retriever's ``reference_distances``)."""
    a, b, o = reference_pairs(tv, max_pairs, seed)
    return Points(KINDS[1], o, np.asarray(distances(a, b), np.float64) if len(a) else np.zeros(0), a, b)


@dataclass(frozen=True)
class Layout:
    """Where the panels of the drawing lie: panel j's plot box (x0, y0, x1, y1) in image px, and the
    axes' ranges: overlap 0..1 left to right, distance 0..``dmax`` bottom to top."""

    boxes: tuple[tuple[int, int, int, int], ...]
    dmax: float
    size: tuple[int, int]  # (W, H)

    def to_px(self, j: int, overlap: np.ndarray, distance: np.ndarray) -> np.ndarray:
        x0, y0, x1, y1 = self.boxes[j]
        o = np.nan_to_num(np.asarray(overlap, np.float64), nan=0.0)
        d = np.asarray(distance, np.float64)
        return np.stack([x0 + o * (x1 - x0), y1 - np.clip(d / self.dmax, 0, 1) * (y1 - y0)], axis=-1)


def axis_max(sets: list[Points]) -> float:
    d = np.concatenate([p.distance[np.isfinite(p.distance)] for p in sets] + [np.zeros(1)])
    return float(max(1.0, np.percentile(d, 99.5) * 1.05)) if len(d) > 1 else 1.0


def draw_scatter(sets: list[Points], width: int = 1400, height: int = 700, title: str = "") -> tuple[np.ndarray, Layout]:
    """(H, W, 3) uint8 drawing of one panel per set with the line d = 1 - o in each, and its ``Layout``."""
    import cv2

    img = np.full((height, width, 3), 24, np.uint8)
    n = max(1, len(sets))
    pw = width // n
    boxes = tuple((j * pw + 70, 60, (j + 1) * pw - 30, height - 60) for j in range(n))
    lay = Layout(boxes, axis_max(sets), (width, height))
    font = cv2.FONT_HERSHEY_SIMPLEX
    for j, pts in enumerate(sets):
        x0, y0, x1, y1 = boxes[j]
        cv2.rectangle(img, (x0, y0), (x1, y1), (90, 90, 90), 1)
        for t in np.linspace(0, 1, 6):
            x = int(x0 + t * (x1 - x0))
            cv2.putText(img, f"{t:.1f}", (x - 12, y1 + 20), font, 0.45, (200, 200, 200), 1, cv2.LINE_AA)
            y = int(y1 - t * (y1 - y0))
            cv2.putText(img, f"{t * lay.dmax:.2f}", (x0 - 55, y + 5), font, 0.45, (200, 200, 200), 1, cv2.LINE_AA)
        cv2.putText(img, "true overlap o", ((x0 + x1) // 2 - 55, y1 + 45), font, 0.55, (220, 220, 220), 1, cv2.LINE_AA)
        cv2.putText(img, f"{pts.kind}: distance d against overlap ({len(pts)} points)", (x0, y0 - 30), font, 0.6,
                    (240, 240, 240), 1, cv2.LINE_AA)
        ok = np.isfinite(pts.distance) & np.isfinite(pts.overlap)
        xy = lay.to_px(j, pts.overlap[ok], pts.distance[ok]).round().astype(int)
        color = COLORS[min(j, len(COLORS) - 1)]
        for x, y in xy:
            cv2.circle(img, (int(x), int(y)), 2, color, -1, cv2.LINE_AA)
        line = lay.to_px(j, np.array([0.0, 1.0]), np.array([1.0, 0.0])).round().astype(int)
        cv2.line(img, tuple(line[0]), tuple(line[1]), LINE_COLOR, 2, cv2.LINE_AA)
        cv2.putText(img, "d = 1 - o (the overlap loss)", (x1 - 250, y0 + 20), font, 0.5, LINE_COLOR, 1, cv2.LINE_AA)
    if title:
        cv2.putText(img, title, (70, 25), font, 0.6, (240, 240, 240), 1, cv2.LINE_AA)
    return img, lay


def ring(image: np.ndarray, layout: Layout, sets: list[Points], marked: dict[int, np.ndarray]) -> np.ndarray:
    """A copy of ``image`` with the points ``marked`` ({set: indices}) ringed white."""
    import cv2

    out = image.copy()
    for j, idx in marked.items():
        for i in np.asarray(idx, np.int64):
            if np.isfinite(sets[j].distance[i]):
                x, y = layout.to_px(j, sets[j].overlap[i], sets[j].distance[i]).round().astype(int)
                cv2.circle(out, (int(x), int(y)), 6, HIGHLIGHT, 2, cv2.LINE_AA)
    return out


def pick(sets: list[Points], layout: Layout, px: float, py: float, radius_px: float = 10.0) -> tuple[int, int] | None:
    """(set, index) of the point drawn nearest image pixel (px, py), within ``radius_px``; else None."""
    for j, (x0, y0, x1, y1) in enumerate(layout.boxes):
        if j < len(sets) and x0 - radius_px <= px <= x1 + radius_px and y0 - radius_px <= py <= y1 + radius_px:
            pts = sets[j]
            if not len(pts):
                return None
            xy = layout.to_px(j, pts.overlap, pts.distance)
            d = np.hypot(xy[:, 0] - px, xy[:, 1] - py)
            d[~np.isfinite(pts.distance)] = np.inf
            i = int(np.argmin(d))
            return (j, i) if d[i] <= radius_px else None
    return None


def scatter_text(sets: list[Points]) -> str:
    """Per set: how many points, and how far they lie from d = 1 - o (mean |d - (1 - o)|)."""
    parts = []
    for p in sets:
        ok = np.isfinite(p.distance) & np.isfinite(p.overlap)
        gap = float(np.mean(np.abs(p.distance[ok] - (1 - p.overlap[ok])))) if ok.any() else float("nan")
        parts.append(f"**{p.kind}**: {len(p)} points, mean |d - (1 - o)| = {gap:.3f}")
    return "  \n".join(parts) + "  \n<small>click a point: its pair opens in overlap debug</small>"
