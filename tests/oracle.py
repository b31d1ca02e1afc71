#!/usr/bin/env python3
"""An independent reference for `tpp build`, used by the end-to-end tests.

Reads the shards with pyarrow (so they are proven readable outside Rust), checks their schema and
metadata, then recomputes every row from the image with its own code: Pillow decoding, a numpy
letterbox (Ultralytics' rounding), onnxruntime's Python API, numpy NMS, a numpy bilinear crop and
scipy's Rotation for the 6D layout. Exits non-zero, naming the row and column, on any mismatch.

Usage: oracle.py OUT IMAGES DETECTOR_MANIFEST LIFTER_MANIFEST
"""
import json
import os
import sys
import tomllib

import numpy as np
import onnxruntime as ort
import pyarrow.parquet as pq
from PIL import Image
from scipy.spatial.transform import Rotation

EXPECTED_SCHEMA = {
    "key": "string", "caption": "string", "image": "string",
    "pose": "fixed_size_list<item: float not null>[135]",
    "betas": "fixed_size_list<item: float not null>[10]",
    "camera": "fixed_size_list<item: float not null>[3]",
    "bbox": "fixed_size_list<item: float not null>[4]",
    "keypoints": "fixed_size_list<item: float not null>[51]",
    "det_score": "float", "width": "int32", "height": "int32",
}


def fail(msg):
    print(f"oracle: {msg}", file=sys.stderr)
    sys.exit(1)


def load_manifest(path):
    with open(path, "rb") as f:
        m = tomllib.load(f)
    return m, os.path.join(os.path.dirname(path), m["model"])


def normalise(rgb_u8, inp):
    x = rgb_u8.astype(np.float32) / 255.0
    if inp["color"] == "bgr":
        x = x[:, :, ::-1]
    x = (x - np.array(inp.get("mean", [0, 0, 0]), np.float32)) / np.array(inp.get("std", [1, 1, 1]), np.float32)
    return x.transpose(2, 0, 1)[None].astype(np.float32)


def letterbox(rgb, size, pad):
    h, w, _ = rgb.shape
    r = min(size / h, size / w)
    nw, nh = int(round(w * r)), int(round(h * r))
    if (nw, nh) != (w, h):
        k = w // nw
        if nw * k != w or nh * k != h:
            fail(f"the oracle only letterboxes integer downscales, got {w}x{h} -> {nw}x{nh}")
        # Exact box average: what OpenCV's INTER_AREA does for an integer factor.
        rgb = np.round(rgb.reshape(nh, k, nw, k, 3).astype(np.float64).mean(axis=(1, 3))).astype(np.uint8)
    dw, dh = (size - nw) / 2, (size - nh) / 2
    top, left = int(round(dh - 0.1)), int(round(dw - 0.1))
    out = np.full((size, size, 3), pad, np.uint8)
    out[top:top + nh, left:left + nw] = rgb
    return out, r, left, top


def iou(a, b):
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def detect(sess, m, rgb):
    inp = m["input"]
    boxed, r, left, top = letterbox(rgb, inp["width"], inp.get("pad", 114))
    out = sess.run([m["output"]["name"]], {inp["name"]: normalise(boxed, inp)})[0][0]
    order = np.argsort(-out[4], kind="stable")
    kept = []
    for a in order:
        if out[4, a] < 0.3:
            break
        cx, cy, w, h = out[:4, a]
        box = [cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2]
        if all(iou(k[0], box) <= 0.6 for k in kept):
            kept.append((box, out[4, a], out[5:, a].reshape(17, 3).copy()))
    box, score, kp = kept[0]
    H, W, _ = rgb.shape
    bb = np.array([(box[0] - left) / r, (box[1] - top) / r, (box[2] - left) / r, (box[3] - top) / r])
    bb = np.clip(bb, 0, [W, H, W, H])
    kp[:, 0] = (kp[:, 0] - left) / r
    kp[:, 1] = (kp[:, 1] - top) / r
    return bb, score, kp


def crop(rgb, bbox, inp):
    """Bilinear sampling of the square crop, black outside (OpenCV warpAffine's convention)."""
    W, H = inp["width"], inp["height"]
    side = inp.get("crop_scale", 1.2) * max(bbox[2] - bbox[0], bbox[3] - bbox[1])
    cw, ch = (side * W / H, side) if W >= H else (side, side * H / W)
    cx, cy = (bbox[0] + bbox[2]) / 2, (bbox[1] + bbox[3]) / 2
    s = W / cw
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    x = (u + 0.5) / s + cx - cw / 2 - 0.5
    y = (v + 0.5) / s + cy - ch / 2 - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    img = rgb.astype(np.float64)
    hh, ww, _ = img.shape

    def px(yy, xx):
        ok = ((yy >= 0) & (yy < hh) & (xx >= 0) & (xx < ww))[..., None]
        return np.where(ok, img[np.clip(yy, 0, hh - 1), np.clip(xx, 0, ww - 1)], 0.0)

    out = (px(y0, x0) * (1 - fx) * (1 - fy) + px(y0, x0 + 1) * fx * (1 - fy)
           + px(y0 + 1, x0) * (1 - fx) * fy + px(y0 + 1, x0 + 1) * fx * fy)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def pose6d(lsess, lm, rgb, bbox):
    inp = lm["input"]
    outs = lm["outputs"]
    x = normalise(crop(rgb, bbox, inp), inp)
    names = ([outs["global_orient"], outs["body_pose"]] if "pose" not in outs else [outs["pose"]])
    res = lsess.run(names + [outs["betas"], outs["camera"]], {inp["name"]: x})
    rots = np.concatenate([r.reshape(1, -1) for r in res[:-2]], axis=1)[0]
    if lm["rotation"] == "rotmat":
        mats = rots.reshape(-1, 3, 3)
    else:
        mats = Rotation.from_rotvec(rots.reshape(-1, 3).astype(np.float64)).as_matrix()
    mats = mats[:22]  # root + body joints 1..21
    six = np.concatenate([mats[:, :, 0], mats[:, :, 1]], axis=1).reshape(-1)
    return np.concatenate([six, np.zeros(3)]), res[-2][0], res[-1][0]


def main():
    out, images, det_manifest, lift_manifest = sys.argv[1:5]
    manifest = json.load(open(os.path.join(out, "manifest.json")))
    dm, dpath = load_manifest(det_manifest)
    lm, lpath = load_manifest(lift_manifest)
    dsess = ort.InferenceSession(dpath, providers=["CPUExecutionProvider"])
    lsess = ort.InferenceSession(lpath, providers=["CPUExecutionProvider"])
    n = 0
    for shard in manifest["shards"]:
        path = os.path.join(out, shard["path"])
        f = pq.ParquetFile(path)
        meta = f.metadata.metadata or {}
        if b"tpp.schema" not in meta or meta[b"tpp.schema_version"] != b"1":
            fail(f"{path}: key-value metadata lacks tpp.schema / tpp.schema_version")
        got = {fld.name: str(fld.type) for fld in f.schema_arrow}
        if got != EXPECTED_SCHEMA:
            fail(f"{path}: schema {got} != {EXPECTED_SCHEMA}")
        if f.metadata.row_group(0).column(0).compression != "ZSTD":
            fail(f"{path}: not zstd-compressed")
        table = f.read()
        if table.num_rows != shard["rows"]:
            fail(f"{path}: {table.num_rows} rows, manifest says {shard['rows']}")
        for row in table.to_pylist():
            where = f"{path} key {row['key']}"
            rgb = np.asarray(Image.open(os.path.join(images, row["image"])).convert("RGB"))
            if (row["width"], row["height"]) != (rgb.shape[1], rgb.shape[0]):
                fail(f"{where}: size {row['width']}x{row['height']} != {rgb.shape[1]}x{rgb.shape[0]}")
            bbox, score, kp = detect(dsess, dm, rgb)
            if not np.allclose(row["bbox"], bbox, atol=1e-3):
                fail(f"{where}: bbox {row['bbox']} != reference {bbox.tolist()}")
            if not np.allclose(row["keypoints"], kp.reshape(-1), atol=1e-3):
                fail(f"{where}: keypoints differ from the reference")
            if abs(row["det_score"] - score) > 1e-5:
                fail(f"{where}: det_score {row['det_score']} != {score}")
            pose, betas, cam = pose6d(lsess, lm, rgb, np.array(row["bbox"], np.float64))
            err = np.abs(np.array(row["pose"]) - pose).max()
            if err > 5e-3:
                j = int(np.abs(np.array(row["pose"]) - pose).argmax())
                fail(f"{where}: pose column {j} differs by {err:.4g} (rust {row['pose'][j]}, reference {pose[j]})")
            if np.abs(np.array(row["betas"]) - betas).max() > 5e-3 or np.abs(np.array(row["camera"]) - cam).max() > 5e-3:
                fail(f"{where}: betas or camera differ from the reference")
            n += 1
    if n == 0:
        fail("no rows to check")
    print(f"oracle: {n} rows match the independent reference")


if __name__ == "__main__":
    main()
