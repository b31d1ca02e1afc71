#!/usr/bin/env python3
"""Converts GTA-Human v1 annotations (Python pickles of numpy arrays) to plain .npz files that
`tpp motion import --gta` reads (tpp never unpickles anything itself). numpy only.

    gta_to_npz.py ANNOTATIONS_DIR OUT_DIR

Each `seq_XXXXXXXX.pkl` becomes `OUT_DIR/seq_XXXXXXXX.npz` with `global_orient` [n, 3],
`body_pose` [n, 69], `transl` [n, 3], `betas` [n, 10] (float64), as GTA-Human's README lists
them; other keys are dropped. The pickles are read with a reader that allows no global but
NumPy's array reconstruction (scripts/safe_pickle.py): a file that asks for anything else (code
to run) is refused, named, and the others are converted.
"""

import sys
from pathlib import Path

import numpy as np

import safe_pickle

KEYS = {"global_orient": 3, "body_pose": 69, "transl": 3, "betas": 10}


def convert(src, dst):
    ann = safe_pickle.load(src)
    if not isinstance(ann, dict):
        raise ValueError(f"{src}: not a dict of arrays (a {type(ann).__name__})")
    out = {}
    for key, width in KEYS.items():
        if key not in ann:
            raise ValueError(f"{src}: no `{key}`")
        a = np.asarray(ann[key], dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != width:
            raise ValueError(f"{src}: `{key}` has shape {a.shape}, expected (n, {width})")
        out[key] = a
    np.savez(dst, **out)


def main(src_dir, out_dir):
    src_dir, out_dir = Path(src_dir), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    failed = 0
    files = sorted(src_dir.glob("*.pkl"))
    for f in files:
        try:
            convert(f, out_dir / (f.stem + ".npz"))
        except Exception as e:  # one bad file never stops the others
            print(f"gta_to_npz: {f}: {e}", file=sys.stderr)
            failed += 1
    print(f"gta_to_npz: {len(files) - failed} of {len(files)} converted into {out_dir}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    sys.exit(main(sys.argv[1], sys.argv[2]))
