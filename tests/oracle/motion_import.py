#!/usr/bin/env python3
"""An independent NumPy/SciPy reimplementation of `tpp motion import`, compared with what tpp
wrote (read back with pyarrow). Prints one JSON object: the keys expected and found, and the
largest difference of any pose value.

    motion_import.py AMASS HUMANML3D GTA_NPZ OUT

It follows HumanML3D's raw_pose_processing (int(fps / 20) strides, per-dataset head trims,
index ranges), its loader (caption ranges in seconds, 40 <= frames < 200), the training frame
of tpp's README (AMASS: -90 deg about x; OpenCV camera: 180 deg about x), the normalisation
(first root at x = z = 0, turned about y to face +z) and mirroring (M R M with M = diag(-1, 1, 1),
SMPL flip permutation, translation x negated); GTA-Human is resampled to 20 fps by slerp.
"""

import csv
import json
import os
import re
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from scipy.spatial.transform import Rotation as R, Slerp

FLIP = [0, 2, 1, 3, 5, 4, 6, 8, 7, 9, 11, 10, 12, 14, 13, 15, 17, 16, 19, 18, 21, 20]
M = np.diag([-1.0, 1.0, 1.0])
AMASS_TO_TRAINING = R.from_euler("x", -90, degrees=True)
CAMERA_TO_TRAINING = R.from_euler("x", 180, degrees=True)
SWAP = {"left": "right", "right": "left", "clockwise": "counterclockwise",
        "counterclockwise": "clockwise", "anticlockwise": "clockwise"}


def swap_words(s):
    def one(m):
        w = m.group(0)
        to = SWAP.get(w.lower())
        if to is None:
            return w
        return to.capitalize() if w[0].isupper() else to
    return re.sub(r"[A-Za-z0-9]+", one, s)


def swap_tokens(s):
    out = []
    for t in s.split(" "):
        if "/" in t:
            w, pos = t.split("/", 1)
            out.append(swap_words(w) + "/" + pos)
        else:
            out.append(swap_words(t))
    return " ".join(out)


def trim(path):
    if "Eyes_Japan_Dataset" in path or "MPI_HDM05" in path:
        return 60
    if "TotalCapture" in path or "MPI_Limits" in path:
        return 20
    if "Transitions_mocap" in path:
        return 10
    return 0


def frames_to_6d(root, body, trans):
    """[T] root rotations, [T, 21] body rotations, [T, 3] → [T, 135] (6D = columns 0 and 1)."""
    T = len(trans)
    mats = np.concatenate([root.as_matrix()[:, None], body.as_matrix().reshape(T, 21, 3, 3)], axis=1)
    six = np.concatenate([mats[..., :, 0], mats[..., :, 1]], axis=-1)  # [T, 22, 6]
    return np.concatenate([six.reshape(T, 132), trans], axis=1)


def normalise(root, trans):
    fwd = root[0].apply([0.0, 0.0, 1.0])
    theta = np.arctan2(fwd[0], fwd[2])
    y = R.from_euler("y", -theta)
    c = np.array([trans[0, 0], 0.0, trans[0, 2]])
    return y * root, y.apply(trans - c)


def mirror(root, body, trans):
    T = len(trans)
    allm = np.concatenate([root.as_matrix()[:, None], body.as_matrix().reshape(T, 21, 3, 3)], axis=1)
    allm = M @ allm[:, FLIP] @ M
    tr = trans.copy()
    tr[:, 0] *= -1
    return R.from_matrix(allm[:, 0]), R.from_matrix(allm[:, 1:].reshape(-1, 3, 3)), tr


def example(root, body, trans, f, t, mirrored):
    r, tr = normalise(root[f:t], trans[f:t])
    b = R.from_matrix(body.as_matrix().reshape(len(trans), 21, 3, 3)[f:t].reshape(-1, 3, 3))
    if mirrored:
        r, b, tr = mirror(r, b, tr)
    return frames_to_6d(r, b, tr)


def inside(root, rel):
    """Whether root/rel lies inside root once every link is followed (tpp reads nothing else)."""
    real, top = os.path.realpath(root / rel), os.path.realpath(root)
    return real.startswith(top + os.sep)


def parse_text(path):
    lines = []
    if not path.is_file():  # tpp reads regular files only (a FIFO is never waited on)
        return None
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        return None
    for line in text.splitlines():
        if not line.strip():
            continue
        parts = line.split("#")
        if len(parts) != 4:
            continue
        try:
            f, t = float(parts[2]), float(parts[3])
        except ValueError:
            continue
        f = 0.0 if np.isnan(f) else f
        t = 0.0 if np.isnan(t) else t
        lines.append((parts[0], parts[1], f, t, f"{parts[2].strip()}-{parts[3].strip()}"))
    return lines


def expected(amass, hml, gta):
    splits = {}
    for s in ["train", "val", "test"]:
        p = hml / f"{s}.txt"
        if p.exists():
            for i in p.read_text().split():
                splits[i] = s
    out = {}
    with open(hml / "index.csv") as fh:
        for row in csv.DictReader(fh):
            try:
                start, end = int(row["start_frame"]), int(row["end_frame"])
            except ValueError:
                continue
            src = row["source_path"]
            name = row["new_name"][:-4]
            rel = src.replace("./pose_data/", "")[:-4] + ".npz"
            if "humanact12" in src:
                continue
            path = amass / rel
            if not inside(amass, rel) or not inside(hml / "texts", name + ".txt"):
                continue
            try:
                d = np.load(path)
                poses = d["poses"][:, :66]
            except Exception:
                continue
            fps = float(d["mocap_framerate"] if "mocap_framerate" in d else d["mocap_frame_rate"])
            stride = int(fps / 20)
            poses = poses[::stride]
            trans = d["trans"][::stride]
            k = trim(src)
            poses, trans = poses[k:], trans[k:]
            if start < 0 or end > len(poses) or start >= end:
                continue
            poses, trans = poses[start:end], trans[start:end]
            betas = d["betas"][:10]
            root = AMASS_TO_TRAINING * R.from_rotvec(poses[:, :3])
            body = R.from_rotvec(poses[:, 3:66].reshape(-1, 3))
            tr = AMASS_TO_TRAINING.apply(trans)
            lines = parse_text(hml / "texts" / f"{name}.txt")
            if not lines:
                continue
            mlines = parse_text(hml / "texts" / f"M{name}.txt")
            if not mlines:
                mlines = [(swap_words(c), swap_tokens(k), f, t, r) for c, k, f, t, r in lines]
            for mirrored, ls, base in [(False, lines, name), (True, mlines, "M" + name)]:
                groups = {}
                for c, k, f, t, r in ls:
                    whole = f == 0.0 and t == 0.0
                    key = base if whole else f"{base}@{r}"
                    a, b = (0, len(poses)) if whole else (min(int(f * 20), len(poses)), min(int(t * 20), len(poses)))
                    groups.setdefault(key, [a, b, [], []])
                    groups[key][2].append(c)
                    groups[key][3].append(k)
                for key, (a, b, caps, toks) in groups.items():
                    n = b - a
                    if n < 40 or n >= 200:
                        continue
                    split = splits.get(base, splits.get(name, ""))
                    out[key] = dict(pose=example(root, body, tr, a, b, mirrored), captions=caps,
                                    tokens=toks, split=split, mirrored=mirrored,
                                    fps=fps / stride, betas=betas)
    for f in sorted(gta.glob("*.npz")):
        d = np.load(f)
        n = len(d["transl"])
        src_t = np.arange(n) / 15.0
        dst_t = np.arange(int(np.floor((n - 1) / 15.0 * 20 + 1e-9)) + 1) / 20.0
        if len(dst_t) < 40:
            continue
        root = Slerp(src_t, R.from_rotvec(d["global_orient"]))(dst_t)
        body = [Slerp(src_t, R.from_rotvec(d["body_pose"][:, 3 * j:3 * j + 3]))(dst_t) for j in range(21)]
        body = R.from_matrix(np.stack([b.as_matrix() for b in body], axis=1).reshape(-1, 3, 3))
        trans = np.stack([np.interp(dst_t, src_t, d["transl"][:, k]) for k in range(3)], axis=1)
        root = CAMERA_TO_TRAINING * root
        trans = CAMERA_TO_TRAINING.apply(trans)
        out["gta/" + f.stem] = dict(pose=example(root, body, trans, 0, len(trans), False), captions=[],
                                   tokens=[], split="train", mirrored=False, fps=20.0,
                                   betas=d["betas"][0])
    return out


def main(amass, hml, gta, out):
    want = expected(Path(amass), Path(hml), Path(gta))
    got = {}
    for shard in sorted((Path(out) / "shards").glob("*.parquet")):
        for r in pq.read_table(shard).to_pylist():
            got[r["key"]] = r
    worst, worst_key, problems = 0.0, None, []
    for key, w in want.items():
        g = got.get(key)
        if g is None:
            problems.append(f"{key}: missing")
            continue
        p = np.array(g["pose"], dtype=np.float64)
        if p.shape != w["pose"].shape:
            problems.append(f"{key}: shape {p.shape} vs {w['pose'].shape}")
            continue
        err = float(np.abs(p - w["pose"]).max())
        if err > worst:
            worst, worst_key = err, key
        for field in ["captions", "tokens", "split", "mirrored"]:
            if g[field] != w[field]:
                problems.append(f"{key}: {field} {g[field]!r} vs {w[field]!r}")
        if abs(g["fps"] - w["fps"]) > 1e-3 or g["frames"] != len(w["pose"]):
            problems.append(f"{key}: fps/frames {g['fps']}/{g['frames']} vs {w['fps']}/{len(w['pose'])}")
        if np.abs(np.array(g["betas"]) - w["betas"]).max() > 1e-6:
            problems.append(f"{key}: betas differ")
    print(json.dumps({
        "expected": sorted(want), "found": sorted(got), "max_abs_error": worst,
        "worst_key": worst_key, "problems": problems,
    }))


if __name__ == "__main__":
    main(*sys.argv[1:5])
