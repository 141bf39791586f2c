"""All-pairs batches (``--loss allpairs``): groups of an anchor and its positives, every pair supervised."""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from groundret.errors import InputError
from groundret.training.augment import Augment, AugmentParams, _quads, augmented_pose, warp_images
from groundret.training.pair_table import PairTable


class AllPairsSampler:
    """Batches of images whose every pair is supervised (``--loss allpairs``).

    A batch is made of groups: an anchor (a training image with positives) and
    ``group_size - 1`` of its positive references (o >= 0.2), drawn from the pair table, so
    each batch holds many overlapping pairs besides the zero ones between groups. The
    overlap of every pair of the same texture is computed exactly from the (augmented)
    poses; pairs of different textures are masked out (their maps are unrelated).

    Batch ``s`` is a pure function of ``default_rng([seed, 13, s])``: exact resume needs
    only the step.
    """

    def __init__(self, table: PairTable, group_size: int = 4) -> None:
        from groundret.training.pairs import POSITIVE_MIN_OVERLAP

        rows = np.concatenate([table.q_rows, table.r_rows])
        uniq, first = np.unique(rows, return_index=True)
        n = len(table)
        poses = np.concatenate([table.q_pose, table.r_pose])
        wh = np.concatenate([table.image_wh, table.image_wh])
        tex = np.concatenate([table.texture, table.texture]) if table.texture is not None else np.zeros(2 * n, np.int64)
        self.row_index = {int(r): i for i, r in enumerate(uniq)}
        self.rows, self.pose, self.wh, self.tex = uniq, poses[first], wh[first], tex[first]
        pos = np.flatnonzero(table.overlap >= POSITIVE_MIN_OVERLAP)
        pos = pos[np.argsort(table.q_rows[pos], kind="stable")]
        self.anchors, starts = np.unique(table.q_rows[pos], return_index=True)
        self.pos_start = np.append(starts, len(pos))
        self.pos_rows = table.r_rows[pos]
        self.group_size = max(1, int(group_size))
        if len(self.anchors) == 0:
            raise InputError(None, "no positive training pairs: --loss allpairs needs overlapping images")

    def draw(self, seed: int, step: int, batch: int, aug: Augment) -> tuple[np.ndarray, AugmentParams]:
        """Store rows (B,) and their augmentation (flip per texture, rotation per image)."""
        rng = np.random.default_rng([seed, 13, step])
        out: list[int] = []
        while len(out) < batch:
            a = int(rng.integers(len(self.anchors)))
            cand = self.pos_rows[self.pos_start[a]:self.pos_start[a + 1]]
            take = min(self.group_size - 1, batch - len(out) - 1)
            out.append(int(self.anchors[a]))
            if take > 0:
                out.extend(rng.choice(cand, take, replace=len(cand) < take).tolist())
        rows = np.asarray(out, np.int64)
        idx = np.array([self.row_index[int(r)] for r in rows])
        # A flip mirrors the world: it must be shared by every image of a texture to keep overlaps true.
        flip_tex = rng.random(int(self.tex.max()) + 1) < aug.flip_p
        lim = math.radians(aug.rotate_deg)
        angle = rng.uniform(-lim, lim, len(rows)) * (rng.random(len(rows)) < aug.rotate_p)
        if not aug.enabled:
            return rows, AugmentParams(np.zeros(len(rows), bool), np.zeros(len(rows)), np.zeros(len(rows)))
        return rows, AugmentParams(flip_tex[self.tex[idx]], angle, angle)

    def overlaps(self, rows: np.ndarray, params: AugmentParams) -> tuple[np.ndarray, np.ndarray]:
        """Symmetric overlaps (B, B) of the augmented images and the same-texture mask (B, B).

        ``o_ij`` is the mean of the two directed overlaps of the ground the images actually
        show (``V = footprint(T A^-1) ∩ footprint(T)``, as ``augmented_overlap``); they are
        equal unless a rotation hid some ground.
        """
        import shapely

        idx = np.array([self.row_index[int(r)] for r in rows], np.int64)
        b = len(rows)
        wh = self.wh[idx]
        tf, ta = augmented_pose(self.pose[idx], wh, params.flip, params.angle_q)
        vis = shapely.intersection(shapely.polygons(_quads(ta, wh)), shapely.polygons(_quads(tf, wh)))
        area = np.maximum(shapely.area(vis), 1e-12)
        mask = self.tex[idx][:, None] == self.tex[idx][None, :]
        iu, ju = np.triu_indices(b, 1)
        keep = mask[iu, ju]
        iu, ju = iu[keep], ju[keep]
        shared = shapely.area(shapely.intersection(vis[iu], vis[ju]))
        o = np.zeros((b, b))
        o[iu, ju] = np.clip(0.5 * (shared / area[iu] + shared / area[ju]), 0.0, 1.0)
        o = o + o.T
        np.fill_diagonal(o, 1.0)
        return o, mask


def make_allpairs_batch(store: "Any", sampler: AllPairsSampler, rows: np.ndarray, params: AugmentParams) -> tuple["Any", "Any", "Any"]:
    """Images (B, 1, h, w) float [0, 1], overlaps (B, B) float32 and the pair mask (B, B) bool."""
    import torch

    x = store.index_select(0, torch.from_numpy(rows)).unsqueeze(1).float().mul_(1.0 / 255.0)
    wh = sampler.wh[[sampler.row_index[int(r)] for r in rows]]
    x = warp_images(x, params.flip, params.angle_q, wh)
    o, mask = sampler.overlaps(rows, params)
    return x, torch.from_numpy(o.astype(np.float32)), torch.from_numpy(mask)

