#!/usr/bin/env python3
"""Regenerates tests/fixtures/rotations.json: axis-angle vectors and what scipy's Rotation makes
of them (matrix, the 6D first-two-columns layout, and the canonical rotation vector with the angle
in [0, pi], and the geodesic angle to the next case's rotation, |log(R_i^T R_{i+1})|). The Rust
rotation tests compare against this file."""
import json
import os

import numpy as np
from scipy.spatial.transform import Rotation

rng = np.random.default_rng(7)
vecs = [rng.normal(size=3) * s for s in (0.1, 0.5, 1.0, 2.0) for _ in range(6)]
vecs += [np.array([0.0, 0.0, 3.1]), np.array([1e-4, -2e-4, 3e-4]), np.array([0.0, 2.5, 0.0]),
         np.array([3.0, 3.0, 0.0])]  # angle > pi: canonical form flips the axis
cases = []
for i, v in enumerate(vecs):
    r = Rotation.from_rotvec(v)
    nxt = Rotation.from_rotvec(vecs[(i + 1) % len(vecs)])
    m = r.as_matrix()
    cases.append({
        "rotvec": [float(x) for x in v],
        "matrix": [float(x) for x in m.reshape(-1)],
        "sixd": [float(x) for x in np.concatenate([m[:, 0], m[:, 1]])],
        "rotvec_canonical": [float(x) for x in r.as_rotvec()],
        "angle_to_next": float((r.inv() * nxt).magnitude()),
    })
out = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "fixtures", "rotations.json")
with open(out, "w") as f:
    json.dump(cases, f, indent=1)
    f.write("\n")
