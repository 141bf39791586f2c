"""Hand-made datasets in the SPEC layout (real image files) for groundviz's tests and benchmarks.

A random smooth floor is photographed by a grid of references and by randomly placed
queries; retrievals (an overlap oracle or a seeded shuffle) and a localization folder are
written in the SPEC formats. Nothing here is used by the viewer itself.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

SIZE = (64, 48)  # (W, H) of every image


def _pose(x: float, y: float, theta_deg: float, size=SIZE) -> np.ndarray:
    """Image-to-map matrix putting the image centre at (x, y), turned by theta."""
    t = math.radians(theta_deg)
    c, s = math.cos(t), math.sin(t)
    w2, h2 = size[0] / 2, size[1] / 2
    return np.array([[c, -s, x - (c * w2 - s * h2)], [s, c, y - (s * w2 + c * h2)], [0, 0, 1.0]])


def make_dataset(out: Path, textures=("concrete", "wood"), refs_side=(6, 4), queries=6, seed=0, size=SIZE,
                 step=(45, 35), floor_side: int | None = None) -> Path:
    """Each texture: a grid of ``refs_side`` references ``step`` map px apart over a random floor,
    ``queries`` test queries with poses; images of ``size`` (W, H). ``floor_side``: a smaller,
    periodic floor (wrapped), for large maps."""
    import cv2

    from groundret.data.pose_files import write_image_list, write_pose_file

    rng = np.random.default_rng(seed)
    for name in textures:
        root = out / name
        (root / "database").mkdir(parents=True)
        (root / "test").mkdir()
        fw, fh = 120 + step[0] * refs_side[0] + size[0], 120 + step[1] * refs_side[1] + size[1]
        if floor_side:
            fw = fh = floor_side
        floor = cv2.GaussianBlur(rng.integers(0, 255, (fh, fw), dtype=np.uint8), (0, 0), 2.0)
        floor = cv2.normalize(floor, None, 0, 255, cv2.NORM_MINMAX)

        def shoot(pose):
            return cv2.warpAffine(floor, np.linalg.inv(pose)[:2], size, flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_WRAP if floor_side else cv2.BORDER_REFLECT)

        ref_paths, ref_poses = [], []
        for j in range(refs_side[1]):
            for i in range(refs_side[0]):
                pose = _pose(60 + step[0] * i, 60 + step[1] * j, float(rng.uniform(-20, 20)), size)
                rel = f"database/{len(ref_paths):05d}.png"
                cv2.imwrite(str(root / rel), shoot(pose))
                ref_paths.append(rel), ref_poses.append(pose)
        q_paths, q_poses = [], []
        for q in range(queries):
            pose = _pose(float(rng.uniform(70, 70 + step[0] * (refs_side[0] - 2))), float(rng.uniform(70, 70 + step[1] * (refs_side[1] - 2))),
                         float(rng.uniform(-180, 180)), size)
            rel = f"test/{q:05d}.png"
            cv2.imwrite(str(root / rel), shoot(pose))
            q_paths.append(rel), q_poses.append(pose)
        write_pose_file(root / "database.txt", ref_paths, np.stack(ref_poses))
        write_image_list(root / "test.test", q_paths)
        write_pose_file(root / "test.txt", q_paths, np.stack(q_poses))
        (root / "calibration.json").write_text(json.dumps({"mm_per_px": 0.5}))
    return out


def write_oracle_retrievals(data: Path, out: Path, k: int = 5, method: str = "oracle", shuffle_seed: int | None = None) -> Path:
    """Top-k by true overlap (or a seeded shuffle of the map with ``shuffle_seed``)."""
    from groundret.data.dataset import load_dataset
    from groundret.geometry.overlap import overlap_matrix
    from groundret.formats import Retrievals, write_retrievals

    ds = load_dataset(data)
    res = Retrievals(method=method, meta={"k": k})
    rng = np.random.default_rng(shuffle_seed)
    for tex in ds.textures.values():
        seq = tex.sequences["test"]
        ov = overlap_matrix(seq.poses, tex.database.poses, tex.image_size).tocsr()
        for qi, q in enumerate(seq.paths):
            row = ov.getrow(qi).toarray()[0]
            order = np.argsort(-row, kind="stable")[:k] if shuffle_seed is None else rng.permutation(len(tex.database))[:k]
            res.add(tex.name, "test", q, [tex.database.paths[j] for j in order], 1.0 - row[order] + 0.01 * np.arange(len(order)))
    return write_retrievals(out, res)


def write_localization(data: Path, folder: Path, fail_every: int = 3, shift_period: int | None = None) -> Path:
    """A localization folder (SPEC section 4): every ``fail_every``-th query unlocalized, the others
    at the true pose shifted by 2 px x the query's index (modulo ``shift_period``, if given), a
    success while that is under 4.8 mm."""
    from groundret.data.dataset import load_dataset
    from groundret.formats import PoseRow, write_localization_summary, write_poses
    from groundret.geometry.overlap import centres

    ds = load_dataset(data)
    folder.mkdir(parents=True, exist_ok=True)
    rows = []
    for tex in ds.textures.values():
        seq = tex.sequences["test"]
        c = centres(seq.poses, tex.image_size)
        for qi, q in enumerate(seq.paths):
            theta = math.degrees(math.atan2(seq.poses[qi][1, 0], seq.poses[qi][0, 0]))
            if qi % fail_every == fail_every - 1:
                row = PoseRow(False)
            else:
                dx = 2.0 * (qi if shift_period is None else qi % shift_period)
                # Rounded to 3 decimals: the values the viewer reads do not depend on the writer's precision.
                row = PoseRow(dx * 0.5 < 4.8, round(float(c[qi, 0]) + dx, 3), round(float(c[qi, 1]), 3),
                              round(theta + 0.5, 3), round(dx * 0.5, 3), 0.5)
            rows.append(((tex.name, "test", q), row))
    write_poses(folder / "poses.tsv", rows)
    write_localization_summary(folder / "localization.json", {"mode": "retrievals", "k": 5, "textures": {}, "mean": {}})
    return folder


def make_sample(root: Path) -> dict[str, Path]:
    """The viewer tests' sample: a dataset, oracle and shuffled retrievals (k = 5), a localization folder."""
    data = make_dataset(root / "data")
    return {"root": root, "data": data,
            "oracle": write_oracle_retrievals(data, root / "oracle.tsv", k=5),
            "shuffled": write_oracle_retrievals(data, root / "shuffled.tsv", k=5, method="shuffled", shuffle_seed=3),
            "loc": write_localization(data, root / "loc")}


def make_pipeline_sample(root: Path) -> dict[str, Path]:
    """The inspection tests' sample: the ``tiny`` preset (concrete, wood; 16 test queries along a
    path each), random and BoW retrievals (k = 5), and the real localization of the random ones
    against their top 2 without ring expansion, the deeper ranking or the whole-map fallback (so
    that some fail, each for its reason)."""
    from groundret.data.synth.generate import generate
    from groundret.localization import localize
    from groundret.retrieval import retrieve

    data = generate(root / "data", preset="tiny", textures=["concrete", "wood"], seed=0)
    out = {"root": root, "data": data}
    for m in ("random", "bow"):
        out[m] = retrieve.main({"method": m, "k": 5, "textures": None, "sequence": None}, data, root / f"{m}.tsv")
    out["loc"] = localize.main({"k": 2, "expand_candidates": 0, "retrieval_depth": 1, "whole_map_fallback": False},
                               data, root / "loc", out["random"])
    return out
