#!/usr/bin/env python3
"""Times `tpp motion import` on a synthetic AMASS + HumanML3D tree of FILES sources, each
SECONDS long at 120 fps (SMPL+H, stored .npz), one index.csv clip of 9 s per source; prints the
source hours, the import's wall time and peak memory, and the rate in hours of source per
second. The motions are those of make_motion_fixture.py (numpy sines), not real data.

    bench_motion_import.py [--files 200] [--seconds 20] [--tpp target/release/tpp] [--keep DIR]
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from make_motion_fixture import motion, save  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--files", type=int, default=200)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--tpp", default="target/release/tpp")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        amass, hml = d / "amass", d / "humanml3d"
        (hml / "texts").mkdir(parents=True)
        rows = ["source_path,start_frame,end_frame,new_name"]
        frames = int(args.seconds * 120)
        for i in range(args.files):
            save(amass / f"KIT/{i // 50}/clip{i:05d}_poses.npz", *motion(frames, 120.0, i % 17), 120.0, "male")
            rows.append(f"./pose_data/KIT/{i // 50}/clip{i:05d}_poses.npy,0,180,{i:06d}.npy")
            (hml / "texts" / f"{i:06d}.txt").write_text(
                "a person walks and turns left.#a/DET person/NOUN walk/VERB and/CCONJ turn/VERB left/ADV#0.0#0.0\n")
        (hml / "index.csv").write_text("\n".join(rows) + "\n")
        size = sum(p.stat().st_size for p in amass.rglob("*.npz"))
        t = time.time()
        out = subprocess.run([args.tpp, "motion", "import", "--amass", str(amass), "--humanml3d", str(hml),
                              "--out", str(d / "out"), "--json", "-q"], capture_output=True, text=True)
        wall = time.time() - t
        if out.returncode != 0:
            sys.exit(out.stderr)
        s = json.loads(out.stdout)
    hours = args.files * args.seconds / 3600
    print(json.dumps({
        "sources": args.files, "source_hours": round(hours, 3), "source_mb": round(size / 1e6, 1),
        "examples": s["counts"]["examples"], "wall_s": round(wall, 2),
        "peak_rss_mib": round(s["peak_rss_mib"], 1),
        "source_hours_per_s": round(hours / wall, 3),
        "estimate_40h_s": round(40 / (hours / wall), 1),
    }))


if __name__ == "__main__":
    main()
