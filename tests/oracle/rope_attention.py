#!/usr/bin/env python3
"""Independent NumPy reference of tpp's temporal attention (train/src/temporal.rs).

    rope_attention.py FILE.npz   ->  {"max_abs_err": ..., "max_abs": ...} on stdout

FILE holds normed features n [B, F, C], the four projections (w [in, out], b [out]), each
motion's real length, the head count and tpp's output `got`. Rotary positions as in
lucidrains/rotary-embedding-torch: theta_i = 10000^(-2i/d), channel pairs (2i, 2i+1) rotated by
p*theta_i; padded frames are never attended to. Written per motion, head and frame with
explicit loops where that is clearer than broadcasting.
"""
import json
import sys

import numpy as np

z = np.load(sys.argv[1])
n = z["n"].astype(np.float64)
B, F, C = n.shape
H = int(z["heads"][0])
d = C // H
lengths = z["lengths"]


def lin(x, w, b):
    return x @ z[w].astype(np.float64) + z[b].astype(np.float64)


def rotate(x):
    """x [F, d]: each position p, pair (2i, 2i+1) turned by p * theta_i."""
    out = np.empty_like(x)
    for p in range(x.shape[0]):
        for i in range(d // 2):
            theta = 10000.0 ** (-2.0 * i / d)
            c, s = np.cos(p * theta), np.sin(p * theta)
            a, b = x[p, 2 * i], x[p, 2 * i + 1]
            out[p, 2 * i] = a * c - b * s
            out[p, 2 * i + 1] = b * c + a * s
    return out


want = np.zeros((B, F, C))
for m in range(B):
    q = lin(n[m], "wq", "bq")
    k = lin(n[m], "wk", "bk")
    v = lin(n[m], "wv", "bv")
    ctx = np.zeros((F, C))
    for h in range(H):
        sl = slice(h * d, (h + 1) * d)
        qh, kh, vh = rotate(q[:, sl]), rotate(k[:, sl]), v[:, sl]
        L = int(lengths[m])
        scores = qh @ kh[:L].T / np.sqrt(d)  # keys: real frames only
        scores -= scores.max(axis=1, keepdims=True)
        w = np.exp(scores)
        w /= w.sum(axis=1, keepdims=True)
        ctx[:, sl] = w @ vh[:L]
    want[m] = lin(ctx, "wo", "bo")

got = z["got"].astype(np.float64)
print(json.dumps({"max_abs_err": float(np.abs(got - want).max()), "max_abs": float(np.abs(want).max())}))
