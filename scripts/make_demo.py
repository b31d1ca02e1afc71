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
* lifter.onnx (smpl, rotation matrices): it recognises which of eight kinds of pose a demo
  person is drawn in (arms up, sitting, squatting, walking, running, waving, arms out, bending;
  see POSE_KINDS) and returns that kind's body pose, upright and facing the camera. Its
  features are how dark in green each cell of a 16x16 grid over the crop is (1 - G, averaged:
  the figure's dark-red limbs; the box and the background are alike in green); a softmax over minus the squared distance to each
  kind's mean features (computed here from rendered figures; temperature TEMPERATURE) blends
  the kinds' axis-angle poses, plus a small linear term of 48 colour statistics (channel means
  of a 4x4 grid) so that no two images give quite the same pose. Rodrigues inside the graph
  gives rotation matrices; betas and a weak-perspective camera come from the colour statistics.
* detector-yolo11n-cost.onnx: the same detector with the compute of YOLO11n-pose beside it
  (a stride-32 convolutional backbone, 2.7M weights and 8.6 GFLOPs at 640x640, fixed batch
  1 as many real exports are), whose output enters the scores times 0: the detections are the
  demo detector's, the time is a real detector's, so benchmarks time real inference without
  real weights.
* lifter_aa.onnx (smplx, axis-angle): the same model gives one `pose` tensor [B, 66] of
  axis-angle (root + 21 body joints).

The example (--example) draws each person as the front view of its kind's pose (SMPL's neutral
skeleton, 5 degrees of noise per joint): dark-red limbs on a light-red box, captioned with one
of its kind's captions. Every example person is checked to be recognised as its kind, through
the crop tpp takes, before it is written.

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
from scipy.spatial.transform import Rotation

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
    w_pose = rng.normal(0.0, 0.012, size=(48, 3 * n_joints)).astype(np.float32)
    w_betas = rng.normal(0.0, 0.2, size=(48, 10)).astype(np.float32)
    w_cam = rng.normal(0.0, 0.05, size=(48, 3)).astype(np.float32)
    return w_pose, w_betas, w_cam


# SMPL's kinematic tree and neutral rest offsets (metres, y up): pose/src/skeleton.rs's table.
PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19]
OFFSETS = np.array([
    [0.0, 0.0, 0.0], [0.05858135, -0.08228004, -0.01766408], [-0.06030973, -0.09051332, -0.01354254],
    [0.00443945, 0.12440352, -0.03838522], [0.04345142, -0.38646945, 0.008037],
    [-0.04325663, -0.3836879, -0.00484304], [0.00448844, 0.1379564, 0.02682033],
    [-0.01479032, -0.42687458, -0.037428], [0.01905555, -0.4200455, -0.03456167],
    [-0.00226458, 0.05603239, 0.00285505], [0.04105436, -0.06028581, 0.12204243],
    [-0.03483987, -0.06210566, 0.13032329], [-0.0133902, 0.21163553, -0.03346758],
    [0.07170245, 0.11399969, -0.01889817], [-0.08295366, 0.11247234, -0.02370739],
    [0.01011321, 0.08893734, 0.05040987], [0.12292141, 0.04520509, -0.019046],
    [-0.11322832, 0.04685326, -0.00847207], [0.2553319, -0.01564902, -0.02294649],
    [-0.26012748, -0.01436928, -0.03126873], [0.26570925, 0.01269811, -0.00737473],
    [-0.26910836, 0.00679372, -0.00602676]])
L_HIP, R_HIP, SPINE1, L_KNEE, R_KNEE, SPINE2, SPINE3 = 1, 2, 3, 4, 5, 6, 9
L_COL, R_COL, L_SH, R_SH, L_EL, R_EL = 13, 14, 16, 17, 18, 19

# The demo's kinds of pose: local axis-angle of SMPL joints (the rest at zero; SMPL's rest is
# a T-pose, x to the body's left, y up, z forward), and their captions.
POSE_KINDS = {
    "arms_up": ({L_SH: [0, 0, 1.35], R_SH: [0, 0, -1.35], L_COL: [0, 0, 0.2], R_COL: [0, 0, -0.2]}, [
        "a person raising both arms", "someone lifts both hands above the head",
        "a woman with her arms up in the air", "a man holding both arms high",
        "a child reaching up with both hands"]),
    "sitting": ({L_HIP: [-1.45, 0, 0.15], R_HIP: [-1.45, 0, -0.15], SPINE1: [0.15, 0, 0],
                 L_SH: [0.0, -0.5, -1.1], R_SH: [0.0, 0.5, 1.1], L_EL: [0, -0.4, 0], R_EL: [0, 0.4, 0]}, [
        "a person sitting on the floor", "someone sits on the ground with the legs stretched out",
        "a woman seated on the floor", "a man sitting down on the grass", "a kid sits on the ground"]),
    "squatting": ({L_HIP: [-1.9, 0, 0.35], R_HIP: [-1.9, 0, -0.35], L_KNEE: [2.1, 0, 0],
                   R_KNEE: [2.1, 0, 0], SPINE1: [0.45, 0, 0], L_SH: [0, -1.2, -0.3], R_SH: [0, 1.2, 0.3]}, [
        "someone squatting, low to the ground", "a person crouches down", "a man in a deep squat",
        "a woman squats on her heels"]),
    "walking": ({L_HIP: [-0.45, 0, 0], R_HIP: [0.35, 0, 0], L_KNEE: [0.25, 0, 0], R_KNEE: [0.55, 0, 0],
                 L_SH: [0.35, 0, -1.25], R_SH: [-0.35, 0, 1.25], L_EL: [0, -0.3, 0], R_EL: [0, 0.3, 0]}, [
        "a man walks forward", "a person walking down the street", "a woman strolling in the park",
        "someone takes a step forward"]),
    "running": ({L_HIP: [-1.0, 0, 0], R_HIP: [0.6, 0, 0], L_KNEE: [0.9, 0, 0], R_KNEE: [1.6, 0, 0],
                 SPINE1: [0.2, 0, 0], L_SH: [0.8, 0, -1.2], R_SH: [-0.8, 0, 1.2],
                 L_EL: [0, -1.6, 0], R_EL: [0, 1.6, 0]}, [
        "une personne qui court", "a runner in full stride", "a jogger running fast",
        "a person sprinting"]),
    "waving": ({R_SH: [0, 0, -0.4], R_EL: [0, 0, -1.7], L_SH: [0, 0, -1.25]}, [
        "a person waves with the right hand", "someone waving hello",
        "a man raising one hand to wave", "a woman waves at the camera"]),
    "arms_out": ({L_COL: [0, 0, 0.05], R_COL: [0, 0, -0.05]}, [
        "a person stretching both arms out to the sides", "someone standing with the arms spread wide",
        'a dancer, "mid-spin", arms out', "a man in a t-pose"]),
    # Bent forward; the arms turned back by the bend (-1.4 about x) so that they hang down.
    "bending": ({SPINE1: [0.6, 0, 0], SPINE2: [0.5, 0, 0], SPINE3: [0.3, 0, 0], L_HIP: [-0.5, 0, 0],
                 R_HIP: [-0.5, 0, 0], L_SH: [-1.091, -1.069, -1.269], R_SH: [-1.091, 1.069, 1.269]}, [
        "a person bends down to pick something up", "someone bending over",
        "a woman leans forward to touch her toes", "a man stooping down"]),
}
KIND_NAMES = list(POSE_KINDS)
TEMPERATURE = 0.125
GRID = 16  # the figure features' grid over the 224x224 crop
# The demo person: a light-red box (red enough for the detector's person score, R - G > 0.5;
# blue low enough for its keypoint scores) with the figure's limbs in dark red (darker in
# green, which the lifter reads); a greyish-violet background with the box's green, so that
# only the limbs tell kinds apart.
BACKGROUND, BOX, LIMB = (110, 100, 160), (255, 100, 60), (150, 0, 0)
MEAN, STD = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])


# The demo people are seen from 23 degrees to their left (a three-quarter view shows depth).
YAW = 0.4


def kind_pose(kind, noise=None):
    """[24, 3] axis-angle of SMPL's 24 joints (hands at rest), the root upright and turned by
    YAW from facing the camera (180 degrees about x in camera coordinates, as HMR 2.0
    regresses an upright person facing it)."""
    aa = np.zeros((24, 3))
    aa[0] = (Rotation.from_rotvec([np.pi, 0.0, 0.0]) * Rotation.from_rotvec([0.0, YAW, 0.0])).as_rotvec()
    for j, v in POSE_KINDS[kind][0].items():
        aa[j] = v
    if noise is not None:
        aa[1:] = (Rotation.from_rotvec(aa[1:]) * Rotation.from_rotvec(noise[1:])).as_rotvec()
    return aa


def figure_2d(aa):
    """The camera's view of a pose (x right, y down, metres; orthographic): 22 joints and the
    top of the head."""
    rots = Rotation.from_rotvec(aa[:22]).as_matrix()
    glob, pos = [None] * 22, np.zeros((22, 3))
    glob[0] = rots[0]
    for j in range(1, 22):
        glob[j] = glob[PARENTS[j]] @ rots[j]
        pos[j] = pos[PARENTS[j]] + glob[PARENTS[j]] @ OFFSETS[j]
    head = pos[15] + glob[15] @ [0.0, 0.1, 0.0]
    uv = np.vstack([pos, head])[:, :2]  # camera coordinates: x right, y down
    return uv


SEGMENTS = [(j, PARENTS[j]) for j in range(1, 22)] + [(22, 15)]


def draw_figure(img, aa, height_px, cx, cy):
    """Draws a person of pose `aa`, `height_px` tall, centred at (cx, cy): its box in BOX, its
    limbs in LIMB. Returns the box (x1, y1, x2, y2)."""
    uv = figure_2d(aa)
    lo, hi = uv.min(0), uv.max(0)
    scale = height_px / (hi[1] - lo[1])
    width = max(3.0, 0.05 * height_px)
    margin = 0.5 * width + 0.04 * height_px
    bw, bh = (hi - lo) * scale + 2 * margin
    # At least 0.55 of its height and 72 px wide: the filter wants 64 px on each side.
    extra = max(0.0, max(0.55 * bh, 72.0) - bw) / 2
    bw += 2 * extra
    x1, y1 = int(round(cx - bw / 2)), int(round(cy - bh / 2))
    x2, y2 = int(round(cx + bw / 2)), int(round(cy + bh / 2))
    img[y1:y2, x1:x2] = BOX
    pts = (uv - lo) * scale + [x1 + margin + extra, y1 + margin]
    yy, xx = np.mgrid[y1:y2, x1:x2]
    p = np.stack([xx + 0.5, yy + 0.5], -1)
    limb = np.zeros(p.shape[:2], bool)
    for a, b in SEGMENTS:
        d = pts[b] - pts[a]
        t = np.clip(((p - pts[a]) @ d) / max(d @ d, 1e-9), 0, 1)
        limb |= ((p - (pts[a] + t[..., None] * d)) ** 2).sum(-1) <= (width / 2) ** 2
    img[y1:y2, x1:x2][limb] = LIMB
    return x1, y1, x2, y2


def crop(rgb, bbox, size=224, crop_scale=1.2):
    """The lifter's square crop (bilinear, black outside): tests/oracle.py's, which matches tpp."""
    side = crop_scale * max(bbox[2] - bbox[0], bbox[3] - bbox[1])
    cx, cy = (bbox[0] + bbox[2]) / 2, (bbox[1] + bbox[3]) / 2
    s = size / side
    u, v = np.meshgrid(np.arange(size), np.arange(size))
    x = (u + 0.5) / s + cx - side / 2 - 0.5
    y = (v + 0.5) / s + cy - side / 2 - 0.5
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


def figure_features(crop_rgb):
    """What the lifter graph computes from a crop: how dark it is in green (1 - G), averaged
    over the 16x16 grid."""
    g = 1.0 - crop_rgb[..., 1] / 255.0
    k = crop_rgb.shape[0] // GRID
    return g.reshape(GRID, k, GRID, k).mean(axis=(1, 3)).reshape(-1)


def noise_of(rng, degrees=5.0):
    """Each joint turned by `degrees` about a random axis."""
    axes = rng.normal(size=(24, 3))
    return axes / np.linalg.norm(axes, axis=1, keepdims=True) * np.radians(degrees)


_CENTRES = None


def kind_centres():
    """Each kind's mean figure features over 16 noisy renders of several sizes."""
    global _CENTRES
    if _CENTRES is None:
        rng = np.random.default_rng(SEED + 5)
        out = []
        for kind in KIND_NAMES:
            fs = []
            for i in range(16):
                img = np.zeros((480, 480, 3), np.uint8)
                img[:] = BACKGROUND
                box = draw_figure(img, kind_pose(kind, noise_of(rng)), 100 + 8 * i, 240, 240)
                fs.append(figure_features(crop(img, box)))
            out.append(np.mean(fs, axis=0))
        _CENTRES = np.array(out, np.float32)
    return _CENTRES


def kind_weights(n_joints):
    """Softmax logits = F @ W + b (minus the squared distance to each centre, over the
    temperature; the common |F|^2 dropped) and the kinds' axis-angle poses [K, 3n]."""
    c = kind_centres().astype(np.float64)
    w = (2.0 * c.T / TEMPERATURE).astype(np.float32)
    b = (-(c ** 2).sum(1) / TEMPERATURE).astype(np.float32)
    poses = np.array([kind_pose(k)[:n_joints].reshape(-1) for k in KIND_NAMES], np.float32)
    return w, b, poses


def recognised(crop_rgb):
    """The kind probabilities the lifter gives a crop (its softmax, in numpy)."""
    w, b, _ = kind_weights(22)
    logits = figure_features(crop_rgb) @ w + b
    p = np.exp(logits - logits.max())
    return p / p.sum()


def lifter_features(g, size):
    """[B, 48] colour statistics and [B, 256] figure features of the normalised crop."""
    i64 = lambda v: g.const(v, np.int64)
    k = size // 4
    pooled = g.op("AveragePool", "img", kernel_shape=[k, k], strides=[k, k])  # [B,3,4,4]
    # 1 - G from the normalised green channel, averaged over the 16x16 grid.
    green = g.op("Slice", "img", i64([1]), i64([2]), i64([1]))
    dark = g.op("Sub", g.const(np.float32(1.0 - MEAN[1])), g.op("Mul", green, g.const(np.float32(STD[1]))))
    cell = size // GRID
    fig = g.op("AveragePool", dark, kernel_shape=[cell, cell], strides=[cell, cell])
    return g.op("Reshape", pooled, i64([0, 48])), g.op("Reshape", fig, i64([0, GRID * GRID])), i64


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
    feats, fig, i64 = lifter_features(g, size)
    w_pose, w_betas, w_cam = lifter_weights(n)
    w_kind, b_kind, kind_poses = kind_weights(n)
    if poison:
        feats = g.op("Mul", feats, g.const(np.float32(np.nan)))
    kind = g.op("Softmax", g.op("Add", g.op("MatMul", fig, g.const(w_kind)), g.const(b_kind)), axis=1)
    aa = g.op("Add", g.op("MatMul", kind, g.const(kind_poses)), g.op("MatMul", feats, g.const(w_pose)))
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
    """A plain demo "person" for the rejection cases: a red box with a darker lower half."""
    ym = (y1 + y2) // 2
    img[y1:ym, x1:x2] = (red, 0, 40)
    img[ym:y2, x1:x2] = (max(red - 60, 0), 0, legs_blue)


PER_KIND = 20  # example images of each kind: 160 in all, enough for a validation set


def make_example(out):
    """160 people (20 of each kind of pose) with captions, plus the cases the filter rejects."""
    os.makedirs(os.path.join(out, "images"), exist_ok=True)
    rng = np.random.default_rng(SEED)
    rows = []
    for i in range(PER_KIND * len(KIND_NAMES)):
        kind = KIND_NAMES[i % len(KIND_NAMES)]
        captions = POSE_KINDS[kind][1]
        w, h = (320, 240) if i % 2 == 0 else (240, 320)
        for attempt in range(100):
            img = np.zeros((h, w, 3), np.uint8)
            img[:] = BACKGROUND
            tall = int(rng.integers(110, 160)) if h == 240 else int(rng.integers(120, 180))
            cx, cy = w / 2 + rng.uniform(-25, 25), h / 2 + rng.uniform(-10, 10)
            box = draw_figure(img, kind_pose(kind, noise_of(rng)), tall, cx, cy)
            inside = box[0] >= 4 and box[1] >= 4 and box[2] <= w - 4 and box[3] <= h - 4
            if inside and recognised(crop(img, box))[KIND_NAMES.index(kind)] >= 0.8:
                break
        else:
            raise SystemExit(f"make_demo.py: no drawing of {kind} is recognised as one")
        name = f"{kind}-{i // len(KIND_NAMES):02d}.png"
        write_png(os.path.join(out, "images", name), img)
        rows.append((name, captions[(i // len(KIND_NAMES)) % len(captions)]))
    img = np.full((240, 320, 3), 200, np.uint8)
    write_png(os.path.join(out, "images", "empty-room.png"), img)
    rows.append(("empty-room.png", "an empty room"))
    img = np.full((240, 320, 3), 200, np.uint8)
    draw_person(img, 20, 50, 80, 200)
    draw_person(img, 210, 45, 280, 210)
    write_png(os.path.join(out, "images", "two-people.png"), img)
    rows.append(("two-people.png", "two friends talking"))
    img = np.full((480, 640, 3), 200, np.uint8)
    draw_person(img, 300, 200, 330, 240)
    write_png(os.path.join(out, "images", "far-away.png"), img)
    rows.append(("far-away.png", "a tiny figure in the distance"))
    rows.append(("missing.png", "this image is not there"))
    rows.append(("../outside.png", "a path that leaves the images folder"))
    rows.append((rows[1][0], "the same image again, a duplicate key"))
    img = np.full((240, 320, 3), 200, np.uint8)
    draw_person(img, 100, 50, 160, 200)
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
