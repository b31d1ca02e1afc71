#!/usr/bin/env python3
"""A plain one-process Python curation pipeline, the yardstick of `cargo bench -p cli --bench
build_throughput`: Pillow decode (full resolution) -> letterbox -> onnxruntime detector ->
greedy NMS and the single-person rule -> Pillow crop -> onnxruntime lifter -> pyarrow Parquet.
It is what a researcher would write first, done with care (one session per model, numpy
throughout), not a strawman; it is not tpp's reference for correctness (tests/oracle.py is).

Usage: bench_python_pipeline.py IMAGES CAPTIONS.csv DETECTOR.onnx LIFTER.onnx OUT.parquet
Prints one JSON line: images, accepted, seconds.
"""
import csv
import json
import os
import sys
import time

import numpy as np
import onnxruntime as ort
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

DET = 640
LIFT = 224
MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)


def letterbox(img):
    w, h = img.size
    s = min(DET / w, DET / h)
    nw, nh = round(w * s), round(h * s)
    canvas = np.full((DET, DET, 3), 114, np.uint8)
    left, top = (DET - nw) // 2, (DET - nh) // 2
    canvas[top:top + nh, left:left + nw] = np.asarray(img.resize((nw, nh), Image.BILINEAR))
    x = canvas.astype(np.float32).transpose(2, 0, 1)[None] / 255.0
    return x, s, left, top


def nms(boxes, scores, iou=0.7):
    order = np.argsort(-scores)
    keep = []
    while order.size:
        i = order[0]
        keep.append(i)
        xx1 = np.maximum(boxes[i, 0], boxes[order[1:], 0])
        yy1 = np.maximum(boxes[i, 1], boxes[order[1:], 1])
        xx2 = np.minimum(boxes[i, 2], boxes[order[1:], 2])
        yy2 = np.minimum(boxes[i, 3], boxes[order[1:], 3])
        inter = np.clip(xx2 - xx1, 0, None) * np.clip(yy2 - yy1, 0, None)
        area = lambda b: (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
        o = inter / (area(boxes[i]) + area(boxes[order[1:]]) - inter + 1e-9)
        order = order[1:][o < iou]
    return keep


def main():
    images, captions, det_path, lift_path, out = sys.argv[1:6]
    so = ort.SessionOptions()
    det = ort.InferenceSession(det_path, so, providers=["CPUExecutionProvider"])
    lift = ort.InferenceSession(lift_path, so, providers=["CPUExecutionProvider"])
    lift_outs = [o.name for o in lift.get_outputs()]
    t0 = time.perf_counter()
    rows = {"caption": [], "image": [], "bbox": [], "pose": []}
    n = 0
    with open(captions, newline="", encoding="utf-8") as f:
        for rec in csv.DictReader(f):
            n += 1
            img = Image.open(os.path.join(images, rec["image"])).convert("RGB")
            x, s, left, top = letterbox(img)
            o = det.run(None, {"images": x})[0][0]  # [56, anchors]
            score = o[4]
            cand = score >= 0.3
            if not cand.any():
                continue
            cx, cy, w, h = o[0][cand], o[1][cand], o[2][cand], o[3][cand]
            boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1)
            keep = nms(boxes, score[cand])
            people = [k for k in keep if score[cand][k] >= 0.5]
            if len(keep) != 1 or len(people) != 1:
                continue
            b = boxes[keep[0]]
            b = np.array([(b[0] - left) / s, (b[1] - top) / s, (b[2] - left) / s, (b[3] - top) / s])
            side = 1.2 * max(b[2] - b[0], b[3] - b[1])
            mx, my = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
            crop = img.crop((int(mx - side / 2), int(my - side / 2), int(mx + side / 2), int(my + side / 2)))
            c = np.asarray(crop.resize((LIFT, LIFT), Image.BILINEAR), np.float32) / 255.0
            c = ((c - MEAN) / STD).transpose(2, 0, 1)[None].astype(np.float32)
            res = lift.run(lift_outs, {"img": c})
            rows["caption"].append(rec["caption"])
            rows["image"].append(rec["image"])
            rows["bbox"].append(b.astype(np.float32).tolist())
            rows["pose"].append(np.concatenate([r.reshape(-1) for r in res]).astype(np.float32).tolist())
    pq.write_table(pa.table(rows), out, compression="zstd")
    print(json.dumps({"images": n, "accepted": len(rows["pose"]), "seconds": time.perf_counter() - t0}))


if __name__ == "__main__":
    main()
