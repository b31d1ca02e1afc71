#!/usr/bin/env python3
"""Writes the demo's motion data: an AMASS + HumanML3D tree in the real layouts (AMASS may not
be redistributed; nothing here is real data), of motions whose captions say what they do.

    make_demo_motions.py OUT

OUT/amass/TPPDemo/<kind>/<kind>_NN_poses.npz   SMPL+H (poses [T,156], trans, betas, gender,
                                                mocap_framerate 60), z-up, forward along -y
OUT/humanml3d/index.csv, texts/NNNNNN.txt, train.txt, val.txt, test.txt

Eight kinds of motion, 12 clips each at other speeds, amplitudes and phases: walking (legs
alternate, the body moves forward), running, jumping, waving, sitting down, turning around,
raising both arms and squatting. Each clip's text file holds three captions of its kind.
Deterministic; written with numpy and scipy only (`scripts/make_motion_fixture.py` is the tests'
tree, which exercises the importer's edge cases instead).
"""

import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation as R

FPS = 60.0
CLIPS = 12
L_HIP, R_HIP, SPINE1, L_KNEE, R_KNEE, SPINE2, SPINE3 = 1, 2, 3, 4, 5, 6, 9
L_SH, R_SH, L_EL, R_EL = 16, 17, 18, 19

CAPTIONS = {
    "walk": ["a person walks forward.", "someone walks straight ahead at a steady pace.",
             "a man walks forward with his arms swinging."],
    "run": ["a person runs forward.", "someone jogs quickly straight ahead.",
            "a man sprints forward."],
    "jump": ["a person jumps up in place.", "someone crouches and jumps straight up.",
             "a man hops up and lands."],
    "wave": ["a person waves with the right hand.", "someone raises the right arm and waves.",
             "a man waves hello."],
    "sit": ["a person sits down.", "someone lowers themselves to sit on a chair.",
            "a man bends his knees and sits down."],
    "turn": ["a person turns around.", "someone turns around in place to face the other way.",
             "a man turns back."],
    "arms_up": ["a person raises both arms.", "someone lifts both arms above the head.",
                "a man puts his hands up in the air."],
    "squat": ["a person squats down and stands up.", "someone does a squat.",
              "a man crouches down and rises again."],
}


def arm_down(side, swing=0.0, lift=0.0):
    """A shoulder's rotation vectors [T, 3] that hang the arm by the side (SMPL's rest is a
    T-pose), swung forward by `swing` and raised sideways by `lift` (radians, [T] or scalars)."""
    s = 1.0 if side == "L" else -1.0
    swing, lift = np.broadcast_arrays(np.atleast_1d(swing), np.atleast_1d(lift))
    zero = np.zeros_like(swing, dtype=float)
    first = R.from_rotvec(np.stack([-swing, zero, zero], 1))
    then = R.from_rotvec(np.stack([zero, zero, s * (lift - 1.25)], 1))
    return (first * then).as_rotvec()


def about_x(angle):
    """Rotation vectors [T, 3] about x."""
    angle = np.atleast_1d(angle).astype(float)
    return np.stack([angle, 0 * angle, 0 * angle], 1)


def clip(kind, k):
    """poses [T, 156] and trans [T, 3] (z-up, facing -y) of clip k of a kind."""
    rng = np.random.default_rng(100 * list(CAPTIONS).index(kind) + k)
    speed = rng.uniform(0.85, 1.15)
    amp = rng.uniform(0.85, 1.15)
    phase = rng.uniform(0, 2 * np.pi)
    seconds = rng.uniform(4.0, 6.0)
    t = np.arange(int(seconds * FPS)) / FPS
    u = t / t[-1]
    n = len(t)
    aa = np.zeros((n, 52, 3))
    fwd = np.zeros(n)  # metres walked forward
    up = np.zeros(n)  # the pelvis above its standing height
    yaw = np.zeros(n)
    aa[:, L_SH], aa[:, R_SH] = arm_down("L", np.zeros(n)), arm_down("R", np.zeros(n))
    if kind in ("walk", "run"):
        run = kind == "run"
        f = (1.4 if run else 0.9) * speed
        psi = 2 * np.pi * f * t + phase
        hip = (0.7 if run else 0.42) * amp
        aa[:, L_HIP], aa[:, R_HIP] = about_x(-hip * np.sin(psi)), about_x(hip * np.sin(psi))
        knee = 1.3 if run else 0.7
        aa[:, L_KNEE] = about_x(0.1 + knee * np.maximum(0.0, np.cos(psi)))
        aa[:, R_KNEE] = about_x(0.1 + knee * np.maximum(0.0, -np.cos(psi)))
        swing = (0.6 if run else 0.35) * amp
        aa[:, L_SH] = arm_down("L", swing=swing * np.sin(psi))
        aa[:, R_SH] = arm_down("R", swing=-swing * np.sin(psi))
        if run:
            aa[:, L_EL], aa[:, R_EL] = [0, -1.4, 0], [0, 1.4, 0]
            aa[:, SPINE1] = [0.2, 0, 0]
        fwd = (3.0 if run else 1.25) * speed * t
        up = (0.04 if run else 0.015) * np.cos(2 * psi)
    elif kind == "jump":
        # Crouch (0.3-0.45), push off, in the air (0.45-0.65), land and stand.
        c = np.interp(u, [0, 0.3, 0.45, 0.5, 0.65, 0.75, 1], [0, 1, 1, 0, 0, 0.7, 0])
        aa[:, L_HIP] = aa[:, R_HIP] = about_x(-1.0 * c * amp)
        aa[:, L_KNEE] = aa[:, R_KNEE] = about_x(1.7 * c * amp)
        aa[:, SPINE1] = about_x(0.4 * c)
        aa[:, L_SH], aa[:, R_SH] = arm_down("L", swing=-0.6 * c), arm_down("R", swing=-0.6 * c)
        up = np.interp(u, [0, 0.45, 0.55, 0.65, 1], [0, 0, 0.35 * amp, 0, 0]) - 0.25 * c
    elif kind == "wave":
        lift = np.interp(u, [0, 0.15, 0.85, 1], [0, 1, 1, 0])
        aa[:, R_SH, 2] = 1.25 - 1.65 * lift
        aa[:, R_EL, 2] = -1.6 * lift + 0.5 * lift * np.sin(2 * np.pi * 1.8 * speed * t + phase)
    elif kind == "sit":
        sit = np.interp(u, [0, 0.2, 0.7, 1], [0, 0, 1, 1])
        aa[:, L_HIP] = aa[:, R_HIP] = about_x(-1.5 * sit)
        aa[:, L_KNEE] = aa[:, R_KNEE] = about_x(1.5 * sit)
        aa[:, SPINE1] = about_x(0.3 * np.sin(np.pi * sit))
        up, fwd = -0.45 * sit, -0.25 * sit
    elif kind == "turn":
        yaw = np.pi * amp * np.interp(u, [0, 0.15, 0.85, 1], [0, 0, 1, 1])
        step = 0.25 * np.sin(2 * np.pi * 1.5 * t + phase) * ((u > 0.15) & (u < 0.85))
        aa[:, L_HIP], aa[:, R_HIP] = about_x(-step), about_x(step)
    elif kind == "arms_up":
        lift = np.interp(u, [0, 0.2, 0.6, 0.85, 1], [0, 0, 1, 1, 0.3]) * 2.6 * amp
        aa[:, L_SH], aa[:, R_SH] = arm_down("L", lift=lift), arm_down("R", lift=lift)
    elif kind == "squat":
        c = 0.5 - 0.5 * np.cos(2 * np.pi * u)
        aa[:, L_HIP] = aa[:, R_HIP] = about_x(-1.6 * c * amp)
        aa[:, L_KNEE] = aa[:, R_KNEE] = about_x(2.0 * c * amp)
        aa[:, SPINE1] = about_x(0.5 * c)
        aa[:, L_SH], aa[:, R_SH] = arm_down("L", swing=-1.3 * c), arm_down("R", swing=-1.3 * c)
        up = -0.5 * c * amp
    # Root: upright in z-up (90 degrees about x), facing -y, turned by the yaw about z.
    heading = rng.uniform(-0.3, 0.3)
    root = R.from_euler("z", (heading + yaw)[:, None] if np.ndim(yaw) else heading) * R.from_euler("x", np.pi / 2)
    aa[:, 0] = root.as_rotvec()
    facing = (np.sin(heading), -np.cos(heading))
    trans = np.stack([facing[0] * fwd, facing[1] * fwd, 0.92 + up], axis=1)
    return aa.reshape(n, 156), trans


def tokens(caption):
    """HumanML3D's word/POS field (the importer keeps it; the POS tags here are rough)."""
    return " ".join(f"{w}/OTHER" for w in caption.rstrip(".").split())


def main(out):
    out = Path(out)
    texts = out / "humanml3d" / "texts"
    texts.mkdir(parents=True, exist_ok=True)
    rows = ["source_path,start_frame,end_frame,new_name"]
    names = []
    for kind, caps in CAPTIONS.items():
        for k in range(CLIPS):
            poses, trans = clip(kind, k)
            path = out / "amass" / "TPPDemo" / kind / f"{kind}_{k:02d}_poses.npz"
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez(path, poses=poses, trans=trans, betas=np.zeros(16), dmpls=np.zeros((len(poses), 8)),
                     gender=np.array("neutral"), mocap_framerate=np.array(FPS))
            name = f"{len(names):06d}"
            frames = len(poses) // 3  # 20 fps after HumanML3D's stride of 3
            rows.append(f"./pose_data/TPPDemo/{kind}/{kind}_{k:02d}_poses.npy,0,{frames},{name}.npy")
            (texts / f"{name}.txt").write_text(
                "".join(f"{c}#{tokens(c)}#0.0#0.0\n" for c in caps))
            names.append(name)
    (out / "humanml3d" / "index.csv").write_text("\n".join(rows) + "\n")
    split = {"train": names[::1], "val": [], "test": []}
    for s, ids in split.items():
        (out / "humanml3d" / f"{s}.txt").write_text(
            "".join(f"{i}\n{'M' + i}\n" for i in ids))
    print(f"make_demo_motions: {len(names)} clips in {out}", file=sys.stderr)


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", help="the folder to write the tree into")
    main(parser.parse_args().out)
