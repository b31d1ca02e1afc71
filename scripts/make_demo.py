#!/usr/bin/env python3
"""Generates tpp's synthetic demo models and the bundled example.

The models are small ONNX graphs in the real export layouts (Ultralytics YOLO-pose; an HMR 2.0 /
PyMAF-X style SMPL regressor), built by hand so that their outputs depend on the image content in
ways a test can predict:

* detector.onnx (yolo-pose): a "person" is a region whose red channel exceeds its green one.
  Each of the 20x20 anchors (stride 32) scores the mean redness (R - G) of its 32x32 cell,
  times whether the 4x4 cell at its centre is occupied; its box is the run of occupied 4x4 cells
  through its centre, along its row (x) and its column (y): the exact extent of an axis-aligned
  rectangle. Its 17 keypoints sit at fixed fractions of the box (a stick-figure template), each
  scored 1 - blue at that spot, so painting part of a person blue removes keypoints.
* lifter.onnx (smpl, rotation matrices): 48 features (channel means of a 4x4 grid over the
  normalised crop) map linearly to axis-angle for the root and 23 SMPL body joints, turned into
  rotation matrices inside the graph (Rodrigues); betas and a weak-perspective camera also come
  from the features.
* detector-yolo11n-cost.onnx: the same detector with the compute of YOLO11n-pose beside it
  (a stride-32 convolutional backbone, 2.7M weights and 8.6 GFLOPs at 640x640, fixed batch
  1 as many real exports are), whose output enters the scores times 0: the detections are the
  demo detector's, the time is a real detector's, so benchmarks time real inference without
  real weights.
* lifter_aa.onnx (smplx, axis-angle): the same features give one `pose` tensor [B, 66] of
  axis-angle (root + 21 body joints).

None of them is a trained model: they exist to exercise the pipeline for real. Real exports plug
in through the manifests (see manifests/README.md).

Usage: make_demo.py [--models DIR] [--example DIR]
"""
import argparse
import csv
import os
import struct
import zlib

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OPSET = 18
SEED = 20230601

# COCO keypoint template (u, v) as fractions of the person box.
KEYPOINT_TEMPLATE = np.array([
    (0.50, 0.08),  # nose
    (0.45, 0.06), (0.55, 0.06),  # eyes
    (0.40, 0.08), (0.60, 0.08),  # ears
    (0.30, 0.22), (0.70, 0.22),  # shoulders
    (0.20, 0.38), (0.80, 0.38),  # elbows
    (0.15, 0.52), (0.85, 0.52),  # wrists
    (0.38, 0.55), (0.62, 0.55),  # hips
    (0.36, 0.75), (0.64, 0.75),  # knees
    (0.35, 0.95), (0.65, 0.95),  # ankles
], dtype=np.float32)


class G:
    """A tiny graph builder: each call adds one node and returns its output name."""

    def __init__(self):
        self.nodes, self.inits, self.n = [], [], 0

    def const(self, arr, dtype=np.float32):
        self.n += 1
        name = f"c{self.n}"
        self.inits.append(numpy_helper.from_array(np.asarray(arr, dtype=dtype), name))
        return name

    def op(self, op_type, *inputs, out=None, **attrs):
        self.n += 1
        name = out or f"t{self.n}"
        self.nodes.append(helper.make_node(op_type, list(inputs), [name], **attrs))
        return name

    def model(self, inputs, outputs, name):
        graph = helper.make_graph(self.nodes, name, inputs, outputs, self.inits)
        m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="tpp make_demo.py")
        m.ir_version = 9
        onnx.checker.check_model(m, full_check=True)
        return m


# The YOLO11n-pose-cost backbone: (in, out, stride) 3x3 convolutions with ReLU.
HEAVY_LAYERS = ([(3, 16, 2), (16, 32, 2)] + [(32, 32, 1)] * 2 + [(32, 64, 2)] + [(64, 64, 1)] * 6
                + [(64, 128, 2)] + [(128, 128, 1)] * 6 + [(128, 256, 2)] + [(256, 256, 1)] * 2)


def heavy_cost(size=640):
    """(weights, multiply-accumulates) of the backbone at size x size."""
    params = macs = 0
    hw = size
    for cin, cout, stride in HEAVY_LAYERS:
        hw //= stride
        params += cin * cout * 9 + cout
        macs += hw * hw * cout * cin * 9
    return params, macs


def detector_model(heavy=False):
    g = G()
    size, cell, stride = 640, 4, 32
    ncell, nanc = size // cell, size // stride  # 160, 20
    i64 = lambda v: g.const(v, np.int64)
    x = "images"
    r = g.op("Slice", x, i64([0]), i64([1]), i64([1]))
    gr = g.op("Slice", x, i64([1]), i64([2]), i64([1]))
    bl = g.op("Slice", x, i64([2]), i64([3]), i64([1]))
    red = g.op("Relu", g.op("Sub", r, gr))  # [B,1,640,640]
    cellred = g.op("AveragePool", red, kernel_shape=[cell, cell], strides=[cell, cell])
    occ4 = g.op("Cast", g.op("Greater", cellred, g.const(0.1)), to=TensorProto.FLOAT)
    occ = g.op("Squeeze", occ4, i64([1]))  # [B,160,160] (y, x)

    def runs(o):
        """Left/right run boundaries along the last axis, in cells: (first, end exclusive)."""
        z = g.op("Sub", g.const(1.0), o)
        pos = g.const(np.arange(ncell, dtype=np.float32))
        dummy = g.op("Mul", o, g.const(float(ncell + 1)))
        t = g.op("CumSum", z, i64(2))
        tr = g.op("CumSum", z, i64(2), reverse=1)
        shape = g.op("Shape", o)
        data_shape = g.op("Concat", g.op("Slice", shape, i64([0]), i64([2])), i64([ncell + 2]), axis=0)
        upd = g.op("Mul", g.op("Add", z, o), pos)  # = pos broadcast to [B,160,160]
        idx_l = g.op("Cast", g.op("Add", g.op("Mul", z, t), dummy), to=TensorProto.INT64)
        idx_r = g.op("Cast", g.op("Add", g.op("Mul", z, tr), dummy), to=TensorProto.INT64)
        zl = g.op("ScatterElements", g.op("ConstantOfShape", data_shape,
                  value=numpy_helper.from_array(np.array([-1.0], np.float32))), idx_l, upd,
                  axis=2, reduction="max")
        zr = g.op("ScatterElements", g.op("ConstantOfShape", data_shape,
                  value=numpy_helper.from_array(np.array([float(ncell)], np.float32))), idx_r, upd,
                  axis=2, reduction="min")
        first = g.op("Add", g.op("GatherElements", zl, g.op("Cast", t, to=TensorProto.INT64), axis=2),
                     g.const(1.0))
        end = g.op("GatherElements", zr, g.op("Cast", tr, to=TensorProto.INT64), axis=2)
        return first, end

    x1c, x2c = runs(occ)
    occt = g.op("Transpose", occ, perm=[0, 2, 1])
    y1t, y2t = runs(occt)
    y1c = g.op("Transpose", y1t, perm=[0, 2, 1])
    y2c = g.op("Transpose", y2t, perm=[0, 2, 1])

    def at_anchors(t):
        """Sample a [B,160,160] cell map at the anchor centres -> [B,400] in pixels."""
        off, step = stride // cell // 2, stride // cell
        s = g.op("Slice", t, i64([off, off]), i64([ncell, ncell]), i64([1, 2]), i64([step, step]))
        return g.op("Reshape", g.op("Mul", s, g.const(float(cell))), i64([0, nanc * nanc]))

    x1, x2, y1, y2 = (at_anchors(t) for t in (x1c, x2c, y1c, y2c))
    off, step = stride // cell // 2, stride // cell
    occ_a = g.op("Reshape", g.op("Slice", occ, i64([off, off]), i64([ncell, ncell]), i64([1, 2]), i64([step, step])),
                 i64([0, nanc * nanc]))
    anc_red = g.op("Reshape", g.op("AveragePool", red, kernel_shape=[stride, stride], strides=[stride, stride]),
                   i64([0, nanc * nanc]))
    score = g.op("Mul", anc_red, occ_a)
    if heavy:
        rng = np.random.default_rng(SEED + 11)
        t = x
        for cin, cout, stride in HEAVY_LAYERS:
            wt = rng.normal(0.0, np.sqrt(2.0 / (9 * cin)), size=(cout, cin, 3, 3)).astype(np.float32)
            t = g.op("Relu", g.op("Conv", t, g.const(wt), g.const(np.zeros(cout, np.float32)),
                                  kernel_shape=[3, 3], pads=[1, 1, 1, 1], strides=[stride, stride]))
        pooled = g.op("Reshape", g.op("ReduceMean", t, i64([1, 2, 3]), keepdims=1), i64([0, 1]))
        score = g.op("Add", score, g.op("Mul", pooled, g.const(0.0)))
    w = g.op("Sub", x2, x1)
    h = g.op("Sub", y2, y1)
    cx = g.op("Mul", g.op("Add", x1, x2), g.const(0.5))
    cy = g.op("Mul", g.op("Add", y1, y2), g.const(0.5))

    # keypoints: [B,17,400]
    u = g.const(KEYPOINT_TEMPLATE[:, 0].reshape(1, 17, 1))
    v = g.const(KEYPOINT_TEMPLATE[:, 1].reshape(1, 17, 1))
    un = lambda t: g.op("Unsqueeze", t, i64([1]))
    kx = g.op("Add", un(x1), g.op("Mul", u, un(w)))
    ky = g.op("Add", un(y1), g.op("Mul", v, un(h)))
    blue = g.op("Reshape", g.op("AveragePool", bl, kernel_shape=[cell, cell], strides=[cell, cell]),
                i64([0, ncell * ncell]))
    cxi = g.op("Clip", g.op("Floor", g.op("Div", kx, g.const(float(cell)))), g.const(0.0), g.const(ncell - 1.0))
    cyi = g.op("Clip", g.op("Floor", g.op("Div", ky, g.const(float(cell)))), g.const(0.0), g.const(ncell - 1.0))
    flat = g.op("Cast", g.op("Add", g.op("Mul", cyi, g.const(float(ncell))), cxi), to=TensorProto.INT64)
    ks = g.op("Sub", g.const(1.0), g.op("Reshape", g.op("GatherElements", blue,
              g.op("Reshape", flat, i64([0, -1])), axis=1), i64([0, 17, nanc * nanc])))
    kp = g.op("Reshape", g.op("Concat", g.op("Unsqueeze", kx, i64([2])), g.op("Unsqueeze", ky, i64([2])),
                                 g.op("Unsqueeze", ks, i64([2])), axis=2), i64([0, 51, nanc * nanc]))
    g.op("Concat", un(cx), un(cy), un(w), un(h), un(score), kp, axis=1, out="output0")
    batch = 1 if heavy else "batch"
    inp = [helper.make_tensor_value_info("images", TensorProto.FLOAT, [batch, 3, size, size])]
    out = [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [batch, 56, nanc * nanc])]
    return g.model(inp, out, "tpp-demo-yolo-pose" + ("-yolo11n-cost" if heavy else ""))


def lifter_weights(n_joints):
    rng = np.random.default_rng(SEED)
    w_pose = rng.normal(0.0, 0.12, size=(48, 3 * n_joints)).astype(np.float32)
    b_pose = rng.normal(0.0, 0.3, size=(3 * n_joints,)).astype(np.float32)
    w_betas = rng.normal(0.0, 0.2, size=(48, 10)).astype(np.float32)
    w_cam = rng.normal(0.0, 0.05, size=(48, 3)).astype(np.float32)
    return w_pose, b_pose, w_betas, w_cam


def lifter_features(g, size):
    i64 = lambda v: g.const(v, np.int64)
    k = size // 4
    pooled = g.op("AveragePool", "img", kernel_shape=[k, k], strides=[k, k])  # [B,3,4,4]
    return g.op("Reshape", pooled, i64([0, 48])), i64


def rodrigues(g, aa, i64, n):
    """[B, n*3] axis-angle -> [B, n, 3, 3] rotation matrices."""
    a = g.op("Reshape", aa, i64([0, n, 3, 1]))
    theta = g.op("Sqrt", g.op("Add", g.op("ReduceSum", g.op("Mul", a, a), i64([2]), keepdims=1), g.const(1e-12)))
    kvec = g.op("Div", a, theta)  # [B,n,3,1]
    kx = g.op("Slice", kvec, i64([0]), i64([1]), i64([2]))
    ky = g.op("Slice", kvec, i64([1]), i64([2]), i64([2]))
    kz = g.op("Slice", kvec, i64([2]), i64([3]), i64([2]))
    zero = g.op("Mul", kx, g.const(0.0))
    neg = lambda t: g.op("Neg", t)
    row = lambda *c: g.op("Concat", *c, axis=3)  # [B,n,1,3]
    kmat = g.op("Concat", row(zero, neg(kz), ky), row(kz, zero, neg(kx)), row(neg(ky), kx, zero), axis=2)
    k2 = g.op("MatMul", kmat, kmat)
    s = g.op("Sin", theta)
    c1 = g.op("Sub", g.const(1.0), g.op("Cos", theta))
    eye = g.const(np.eye(3, dtype=np.float32).reshape(1, 1, 3, 3))
    return g.op("Add", eye, g.op("Add", g.op("Mul", s, kmat), g.op("Mul", c1, k2)))


def lifter_model(layout, poison=False):
    """`poison` makes every output NaN (a test model for the non_finite_pose path)."""
    g = G()
    size = 224
    n = 24 if layout == "rotmat" else 22
    feats, i64 = lifter_features(g, size)
    w_pose, b_pose, w_betas, w_cam = lifter_weights(n)
    if poison:
        feats = g.op("Mul", feats, g.const(np.float32(np.nan)))
    aa = g.op("Add", g.op("MatMul", feats, g.const(w_pose)), g.const(b_pose))
    g.op("MatMul", feats, g.const(w_betas), out="betas")
    cam = g.op("MatMul", feats, g.const(w_cam))
    g.op("Add", cam, g.const([0.9, 0.0, 0.0]), out="pred_cam")
    if layout == "rotmat":
        rot = rodrigues(g, aa, i64, n)
        g.op("Slice", rot, i64([0]), i64([1]), i64([1]), out="global_orient")
        g.op("Slice", rot, i64([1]), i64([n]), i64([1]), out="body_pose")
        outs = [helper.make_tensor_value_info("global_orient", TensorProto.FLOAT, ["batch", 1, 3, 3]),
                helper.make_tensor_value_info("body_pose", TensorProto.FLOAT, ["batch", 23, 3, 3])]
    else:
        g.op("Identity", aa, out="pose")
        outs = [helper.make_tensor_value_info("pose", TensorProto.FLOAT, ["batch", 3 * n])]
    outs += [helper.make_tensor_value_info("betas", TensorProto.FLOAT, ["batch", 10]),
             helper.make_tensor_value_info("pred_cam", TensorProto.FLOAT, ["batch", 3])]
    inp = [helper.make_tensor_value_info("img", TensorProto.FLOAT, ["batch", 3, size, size])]
    return g.model(inp, outs, f"tpp-demo-smpl-regressor-{layout}")


def write_png(path, rgb):
    """A minimal 8-bit RGB PNG writer (no imaging library needed)."""
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))
    chunk = lambda tag, data: (struct.pack(">I", len(data)) + tag + data
                               + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def draw_person(img, x1, y1, x2, y2, red=255, legs_blue=0):
    """A demo "person": a red box with a darker lower half (so the lifter sees structure)."""
    ym = (y1 + y2) // 2
    img[y1:ym, x1:x2] = (red, 0, 40)
    img[ym:y2, x1:x2] = (max(red - 60, 0), 0, legs_blue)


def make_example(out):
    """A dozen images with captions: mostly one person, plus the cases the filter rejects."""
    os.makedirs(os.path.join(out, "images"), exist_ok=True)
    rng = np.random.default_rng(SEED)
    rows = []
    captions = [
        "a person raising both arms", "someone squatting, low to the ground", "a man walks forward",
        "a woman stands still, arms crossed", "a dancer, \"mid-spin\"", "une personne qui court",
        "kid jumping over a puddle", "a person bends down to pick something up",
    ]
    for i, cap in enumerate(captions):
        h, w = (480, 640) if i % 2 == 0 else (640, 480)
        img = np.full((h, w, 3), 200, np.uint8)
        img[:, :, 2] = 220  # bluish-grey background, not red
        pw, ph = int(rng.integers(90, 160)), int(rng.integers(200, 300))
        x1, y1 = int(rng.integers(10, w - pw - 10)), int(rng.integers(10, h - ph - 10))
        draw_person(img, x1, y1, x1 + pw, y1 + ph, red=int(rng.integers(200, 256)))
        name = f"person-{i:02d}.png"
        write_png(os.path.join(out, "images", name), img)
        rows.append((name, cap))
    img = np.full((480, 640, 3), 200, np.uint8)
    write_png(os.path.join(out, "images", "empty-room.png"), img)
    rows.append(("empty-room.png", "an empty room"))
    img = np.full((480, 640, 3), 200, np.uint8)
    draw_person(img, 40, 100, 160, 400)
    draw_person(img, 420, 90, 560, 420)
    write_png(os.path.join(out, "images", "two-people.png"), img)
    rows.append(("two-people.png", "two friends talking"))
    img = np.full((480, 640, 3), 200, np.uint8)
    draw_person(img, 300, 200, 330, 240)
    write_png(os.path.join(out, "images", "far-away.png"), img)
    rows.append(("far-away.png", "a tiny figure in the distance"))
    rows.append(("missing.png", "this image is not there"))
    rows.append(("../outside.png", "a path that leaves the images folder"))
    rows.append(("person-01.png", "the same image again, a duplicate key"))
    img = np.full((480, 640, 3), 200, np.uint8)
    draw_person(img, 200, 100, 320, 400)
    write_png(os.path.join(out, "images", "no-caption.png"), img)
    rows.append(("no-caption.png", "   "))
    with open(os.path.join(out, "captions.csv"), "w", newline="", encoding="utf-8") as f:
        wr = csv.writer(f)
        wr.writerow(["image", "caption"])
        wr.writerows(rows)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--models", default=os.path.join(here, "..", "manifests", "demo"))
    ap.add_argument("--example", default=None, help="also write the example images and captions here")
    args = ap.parse_args()
    os.makedirs(args.models, exist_ok=True)
    for name, model in (("detector.onnx", detector_model()),
                        ("detector-yolo11n-cost.onnx", detector_model(heavy=True)),
                        ("lifter.onnx", lifter_model("rotmat")),
                        ("lifter_aa.onnx", lifter_model("axis-angle")),
                        ("lifter_nan.onnx", lifter_model("rotmat", poison=True))):
        path = os.path.join(args.models, name)
        tmp = path + ".tmp"
        onnx.save(model, tmp)
        os.replace(tmp, path)
    if args.example:
        make_example(args.example)


if __name__ == "__main__":
    main()
