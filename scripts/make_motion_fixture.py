#!/usr/bin/env python3
"""Writes a small AMASS + HumanML3D + GTA-Human tree in the real layouts, for the tests of
`tpp motion import` (AMASS's licence forbids redistributing it; nothing here is real data).

    make_motion_fixture.py OUT

OUT/amass/<Dataset>/<subject>/<name>_poses.npz   SMPL+H (poses [T,156]) and SMPL-X ([T,165]) files,
                                                  60/100/120/250/59.99 fps, gender as str and as
                                                  bytes, mocap_framerate / mocap_frame_rate,
                                                  stored and deflated zips, one corrupt file
OUT/humanml3d/index.csv, texts/*.txt, train.txt, val.txt, test.txt
OUT/gta/annotations/seq_*.pkl                     GTA-Human v1 pickles (dicts of numpy arrays)
OUT/expected_rows.json                            what each index.csv row must become

The motions are smooth and deterministic (sines), upright in AMASS's z-up world, turning and
walking, so that frame conversion, normalisation and mirroring all have work to do. Two clips
are exact mirror images of each other ("raises the left hand" / "raises the right hand").
"""

import json
import os
import pickle
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation as R

# SMPL's left/right pairing of joints 0..21 (SPIN's SMPL_JOINTS_FLIP_PERM).
FLIP = [0, 2, 1, 3, 5, 4, 6, 8, 7, 9, 11, 10, 12, 14, 13, 15, 17, 16, 19, 18, 21, 20]


def motion(frames, fps, seed, cols=156):
    """poses [T, cols] and trans [T, 3] of an upright, turning, walking body in z-up."""
    t = np.arange(frames) / fps
    rng = np.random.default_rng(seed)
    poses = np.zeros((frames, cols))
    yaw = 0.4 * np.sin(0.5 * t + seed) + 0.3 * seed
    tilt = 0.05 * np.sin(1.3 * t)
    root = R.from_euler("z", yaw[:, None]) * R.from_euler("x", (np.pi / 2 + tilt)[:, None])
    poses[:, :3] = root.as_rotvec()
    amp = rng.uniform(0.05, 0.4, size=(21, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(21, 3))
    freq = rng.uniform(0.5, 2.0, size=(21, 3))
    for j in range(21):
        poses[:, 3 + 3 * j:6 + 3 * j] = amp[j] * np.sin(freq[j] * t[:, None] + phase[j])
    # Hands and the rest: something, so that [:, :66] is really what is read.
    poses[:, 66:] = 0.01 * np.sin(t[:, None] + np.arange(cols - 66))
    trans = np.stack([0.8 * t + seed, 0.3 * np.sin(0.7 * t), 0.9 + 0.02 * np.sin(3 * t)], axis=1)
    return poses, trans


def raise_hand(frames, fps):
    """A body raising its left arm (joints 16 left_shoulder, 18 left_elbow) while standing."""
    t = np.arange(frames) / fps
    poses = np.zeros((frames, 156))
    poses[:, :3] = (R.from_euler("z", 0.3) * R.from_euler("x", np.pi / 2)).as_rotvec()
    lift = np.clip(t / (frames / fps), 0, 1) * 1.4
    poses[:, 3 * 16:3 * 16 + 3] = np.stack([0.1 * lift, 0.2 * lift, lift], axis=1)
    poses[:, 3 * 18:3 * 18 + 3] = np.stack([0 * lift, -0.5 * lift, 0.1 * lift], axis=1)
    poses[:, 3 * 3:3 * 3 + 3] = 0.05 * np.sin(t)[:, None]
    trans = np.stack([0.2 + 0.01 * t, 0.1 * np.ones_like(t), 0.92 + 0.0 * t], axis=1)
    return poses, trans


def mirrored(poses, trans):
    """The mirror image in z-up (SMPL flip permutation, axis-angle y and z negated, trans x)."""
    p = poses[:, :66].reshape(-1, 22, 3)[:, FLIP].copy()
    p[..., 1:] *= -1
    out = poses.copy()
    out[:, :66] = p.reshape(-1, 66)
    tr = trans.copy()
    tr[:, 0] *= -1
    return out, tr


def save(path, poses, trans, fps, gender, compressed=False, rate_key="mocap_framerate"):
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = dict(
        poses=poses,
        trans=trans,
        betas=np.linspace(-1, 1, 16),
        dmpls=np.zeros((len(poses), 8)),
        gender=np.array(gender),
        **{rate_key: np.array(fps)},
    )
    (np.savez_compressed if compressed else np.savez)(path, **arrays)


def main(out):
    out = Path(out)
    amass = out / "amass"
    hml = out / "humanml3d"
    texts = hml / "texts"
    texts.mkdir(parents=True, exist_ok=True)

    walk = motion(1000, 100.0, 1)  # KIT: 100 fps, stride 5 → 200 frames
    save(amass / "KIT/3/walk_poses.npz", *walk, 100.0, "male")
    cmu = motion(1200, 120.0, 2)  # 120 fps, stride 6 → 200; deflated; gender as bytes
    save(amass / "CMU/01/01_01_poses.npz", *cmu, 120.00004577636719, b"female", compressed=True)
    save(amass / "Eyes_Japan_Dataset/aita/walk-01_poses.npz", *motion(600, 60.0, 3), 60.0, "male")
    save(amass / "MPI_HDM05/bk/HDM_bk_01_poses.npz", *motion(3000, 250.0, 4), 250.0, b"male")
    save(amass / "SSM_synced/s3/punch_poses.npz", *motion(300, 59.9999885559082, 5), 59.9999885559082, "female")
    # SMPL-X G: 165 columns and the other spelling of the rate.
    save(amass / "TotalCapture/s1/acting1_poses.npz", *motion(450, 60.0, 6, cols=165), 60.0, "male",
         rate_key="mocap_frame_rate")
    left = raise_hand(300, 60.0)
    save(amass / "ACCAD/s/raise_left_poses.npz", *left, 60.0, "male")
    save(amass / "ACCAD/s/raise_right_poses.npz", *mirrored(*left), 60.0, "male")
    (amass / "BMLmovi").mkdir(parents=True, exist_ok=True)
    (amass / "BMLmovi/broken_poses.npz").write_bytes(b"PK\x03\x04 not really a zip")
    (out / "secret").mkdir(parents=True, exist_ok=True)
    save(out / "secret/x_poses.npz", *motion(1000, 100.0, 7), 100.0, "male")
    (amass / "KIT/3/link_poses.npz").symlink_to(out / "secret/x_poses.npz")

    # (source, start, end, name, expected)
    rows = [
        ("KIT/3/walk_poses", "0", "120", "000000", "imported"),
        ("KIT/3/walk_poses", "100", "160", "000001", "imported"),
        ("CMU/01/01_01_poses", "10", "190", "000002", "imported"),
        ("Eyes_Japan_Dataset/aita/walk-01_poses", "0", "100", "000003", "imported"),
        ("MPI_HDM05/bk/HDM_bk_01_poses", "0", "150", "000004", "imported"),
        ("SSM_synced/s3/punch_poses", "0", "100", "000005", "imported"),
        ("TotalCapture/s1/acting1_poses", "0", "80", "000006", "imported"),
        ("humanact12/humanact12/P11G01R02F1812T1847A0402", "0", "-1", "000007", "no_smpl"),
        ("KIT/3/walk_poses", "150", "260", "000008", "bad_frame_range"),
        ("KIT/9/missing_poses", "0", "50", "000009", "missing_source"),
        ("NoSuchDataset/x/y_poses", "0", "50", "000010", "missing_source"),
        ("KIT/3/walk_poses", "0", "30", "000011", "too_short"),
        ("CMU/01/01_01_poses", "0", "200", "000012", "imported"),
        ("KIT/3/walk_poses", "0", "100", "000013", "missing_text"),
        ("BMLmovi/broken_poses", "0", "50", "000014", "unreadable_source"),
        ("ACCAD/s/raise_left_poses", "0", "100", "000015", "imported"),
        ("ACCAD/s/raise_right_poses", "0", "100", "000016", "imported"),
        # Files outside the input folders are never read: `..` out of --amass, a link out of
        # it, a new_name out of texts/ (each names a real, readable motion or text).
        ("../secret/x_poses", "0", "100", "000018", "bad_path"),
        ("KIT/3/link_poses", "0", "100", "000019", "bad_path"),
        ("KIT/3/walk_poses", "0", "100", "../outside", "bad_path"),
        # A text file that is not UTF-8, and one that is a FIFO (never waited on).
        ("KIT/3/walk_poses", "0", "100", "000020", "bad_text"),
        ("KIT/3/walk_poses", "0", "100", "000021", "bad_text"),
    ]
    lines = ["source_path,start_frame,end_frame,new_name"]
    for src, a, b, name, _ in rows:
        lines.append(f"./pose_data/{src}.npy,{a},{b},{name}.npy")
    lines.append("./pose_data/KIT/3/walk_poses.npy,abc,10,000017.npy")
    (hml / "index.csv").write_text("\n".join(lines) + "\n")
    expected = {str(i + 1): r[4] for i, r in enumerate(rows)}
    expected[str(len(rows) + 1)] = "bad_index_row"

    def text(name, *lines):
        (texts / f"{name}.txt").write_text("".join(l + "\n" for l in lines))

    text("000000",
         "a person walks forward and turns left.#a/DET person/NOUN walk/VERB forward/ADV and/CCONJ turn/VERB left/ADV#0.0#0.0",
         "someone strolls.#someone/PRON stroll/VERB#0.0#0.0",
         "the person steps with the right foot#the/DET person/NOUN step/VERB with/ADP the/DET right/ADJ foot/NOUN#1.0#3.5",
         "this line is malformed#only three fields")
    text("000001", "a person walks.#a/DET person/NOUN walk/VERB#0.0#0.0")
    # Shipped mirror text: used as is (not regenerated).
    text("M000001", "a person walks (shipped mirror text).#a/DET person/NOUN walk/VERB#0.0#0.0")
    text("000002", "turns counterclockwise to the left, then anticlockwise.#turn/VERB counterclockwise/ADV to/ADP the/DET left/NOUN then/ADV anticlockwise/ADV#0.0#0.0")
    text("000003", "a person waves.#a/DET person/NOUN wave/VERB#nan#0.0")
    text("000004", "a person dances.#a/DET person/NOUN dance/VERB#0.0#0.0")
    text("000005", "a person punches.#a/DET person/NOUN punch/VERB#0.0#0.0")
    text("000006", "a person acts.#a/DET person/NOUN act/VERB#0.0#0.0")
    text("000008", "never used.#never/ADV use/VERB#0.0#0.0")
    text("000011", "too short.#too/ADV short/ADJ#0.0#0.0")
    # A 200-frame clip: the whole clip is too long, its sub-range is not.
    text("000012",
         "a long walk.#a/DET long/ADJ walk/NOUN#0.0#0.0",
         "a short part of it.#a/DET short/ADJ part/NOUN of/ADP it/PRON#2.0#6.0")
    text("000014", "broken.#broken/ADJ#0.0#0.0")
    text("000015", "a person raises the left hand.#a/DET person/NOUN raise/VERB the/DET left/ADJ hand/NOUN#0.0#0.0")
    text("000016", "a person raises the right hand.#a/DET person/NOUN raise/VERB the/DET right/ADJ hand/NOUN#0.0#0.0")
    for name in ["000018", "000019"]:
        text(name, "a secret.#a/DET secret/NOUN#0.0#0.0")
    (hml / "outside.txt").write_text("a person outside.#a/DET person/NOUN outside/ADV#0.0#0.0\n")
    (texts / "000020.txt").write_bytes(b"caf\xe9 au lait.#caf\xe9/NOUN#0.0#0.0\n")
    os.mkfifo(texts / "000021.txt")

    (hml / "train.txt").write_text("\n".join(
        ["000000", "M000000", "000002", "M000002", "000003", "M000003", "000004", "M000004",
         "000015", "M000015", "000016", "M000016"]) + "\n")
    (hml / "val.txt").write_text("000001\nM000001\n")
    (hml / "test.txt").write_text("000005\nM000005\n000006\nM000006\n")

    # GTA-Human v1: pickled dicts of numpy arrays, OpenCV camera frame (y down, z forward).
    gta = out / "gta/annotations"
    gta.mkdir(parents=True, exist_ok=True)
    for seq, n in [(1, 60), (2, 10)]:
        t = np.arange(n) / 15.0
        # Upright facing the camera in OpenCV coordinates: 180° about x, turning slowly.
        root = R.from_euler("y", (0.2 * t)[:, None]) * R.from_euler("x", np.pi)
        ann = dict(
            is_male=True,
            fov=50.0,
            num_frames=n,
            global_orient=root.as_rotvec(),
            body_pose=0.1 * np.sin(t[:, None] + np.arange(69)),
            transl=np.stack([0.1 * t, 0.2 + 0 * t, 5.0 - 0.3 * t], axis=1),
            betas=np.tile(np.linspace(-0.5, 0.5, 10), (n, 1)),
            bbox_xywh=np.zeros((n, 4)),
        )
        with open(gta / f"seq_{seq:08d}.pkl", "wb") as f:
            pickle.dump(ann, f)

    (out / "expected_rows.json").write_text(json.dumps(expected, indent=1))


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", help="the folder to write the tree into")
    main(parser.parse_args().out)
