#!/usr/bin/env python3
"""Independent checks of what `tpp sample motion` writes, with NumPy, SciPy and Pillow.

    motion_sample.py SAMPLE.npz SAMPLE.bvh SAMPLE.gif  ->  JSON on stdout

- the .npz as AMASS tools read it: keys, dtypes, shapes; hands zero; `poses` (z-up axis-angle)
  turned into the training frame (y up: a -90 degree turn about x) must equal the 6D rotations
  in `pose6d`, decoded here by Gram-Schmidt of its two columns;
- the BVH parsed from scratch (hierarchy, offsets, channel order) and its forward kinematics
  computed with scipy's intrinsic 'ZYX' Euler angles, returned for the caller to compare with
  tpp's own forward kinematics of `pose6d`;
- the GIF's frame count and per-frame duration, read with Pillow.
"""
import json
import sys

import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation as R

npz_path, bvh_path, gif_path = sys.argv[1:4]
z = np.load(npz_path)
out = {"keys": sorted(z.files)}
out["dtypes"] = {k: str(z[k].dtype) for k in ("poses", "trans", "betas", "mocap_framerate")}
out["shapes"] = {k: list(z[k].shape) for k in z.files}
out["gender"] = str(z["gender"])
out["mocap_framerate"] = float(z["mocap_framerate"])
poses, p6 = z["poses"], z["pose6d"].astype(np.float64)
out["hands_abs_max"] = float(np.abs(poses[:, 66:]).max())
T = poses.shape[0]


def gram_schmidt(six):
    a, b = six[..., 0:3], six[..., 3:6]
    c1 = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - (c1 * b).sum(-1, keepdims=True) * c1
    c2 = b / np.linalg.norm(b, axis=-1, keepdims=True)
    c3 = np.cross(c1, c2)
    return np.stack([c1, c2, c3], axis=-1)  # columns


rot6 = gram_schmidt(p6[:, :132].reshape(T, 22, 6))
aa = poses[:, :66].reshape(T, 22, 3)
mats = R.from_rotvec(aa.reshape(-1, 3)).as_matrix().reshape(T, 22, 3, 3)
to_y_up = R.from_euler("x", -90, degrees=True).as_matrix()
mats[:, 0] = to_y_up @ mats[:, 0]
out["rotation_max_err"] = float(np.abs(mats - rot6).max())
out["trans_max_err"] = float(np.abs(z["trans"] @ to_y_up.T - p6[:, 132:135]).max())

# --- BVH, parsed from scratch ---
lines = open(bvh_path).read().split("\n")
names, parents, offsets, channels = [], [], [], []
stack, cur, i = [], None, 0
while not lines[i].strip().startswith("MOTION"):
    tok = lines[i].split()
    if tok and tok[0] in ("ROOT", "JOINT"):
        names.append(tok[1])
        parents.append(stack[-1] if stack else -1)
        offsets.append(None)
        channels.append([])
        cur = len(names) - 1
    elif tok and tok[0] == "End":
        cur = None  # an End Site: its offset is not a joint's
    elif tok and tok[0] == "{":
        stack.append(cur)
    elif tok and tok[0] == "}":
        stack.pop()
        cur = stack[-1] if stack else None
    elif tok and tok[0] == "OFFSET" and cur is not None:
        offsets[cur] = [float(v) for v in tok[1:4]]
    elif tok and tok[0] == "CHANNELS":
        channels[cur] = tok[2:]
    i += 1
frames = int(lines[i + 1].split()[1])
frame_time = float(lines[i + 2].split()[2])
data = np.array([[float(v) for v in l.split()] for l in lines[i + 3:i + 3 + frames]])
out["bvh"] = {"joints": names, "frames": frames, "frame_time": frame_time}
pos = np.zeros((frames, len(names), 3))
for f in range(frames):
    col, glob = 0, [None] * len(names)
    for j, name in enumerate(names):
        ch = channels[j]
        vals = dict(zip(ch, data[f, col:col + len(ch)]))
        col += len(ch)
        order = "".join(c[0] for c in ch if c.endswith("rotation"))
        local = R.from_euler(order.upper(), [vals[c + "rotation"] for c in order], degrees=True).as_matrix()
        if parents[j] < 0:
            pos[f, j] = [vals["Xposition"], vals["Yposition"], vals["Zposition"]]
            glob[j] = local
        else:
            p = parents[j]
            pos[f, j] = pos[f, p] + glob[p] @ np.array(offsets[j])
            glob[j] = glob[p] @ local
out["bvh_positions"] = {n: pos[:, j].tolist() for j, n in enumerate(names)}

# --- GIF ---
im = Image.open(gif_path)
durations = []
for k in range(im.n_frames):
    im.seek(k)
    durations.append(im.info.get("duration"))
out["gif"] = {"frames": im.n_frames, "durations_ms": sorted(set(durations)), "size": list(im.size)}
print(json.dumps(out))
