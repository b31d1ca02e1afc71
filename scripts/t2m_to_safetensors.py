#!/usr/bin/env python3
"""Converts the T2M evaluator you bring into the folder `tpp eval motion --evaluator` reads.

Inputs (from the text-to-motion project, EricGuo5513/text-to-motion, or MDM's
`prepare/download_t2m_evaluators.sh` and `prepare/download_glove.sh`; their licences are yours
to check):
  --t2m DIR     the `checkpoints/t2m` folder: text_mot_match/model/finest.tar and
                Comp_v6_KLD01/meta/{mean,std}.npy
  --glove DIR   our_vab_data.npy, our_vab_words.pkl, our_vab_idx.pkl

Writes --out (a new or empty folder): the three encoders' state dicts as safetensors with their
original PyTorch key names (float32), the word → row map as JSON, the vectors and the evaluator's
feature statistics copied byte for byte, and manifest.json with the sha256 of every file written
and of every source read. Opening finest.tar needs `torch` (pip install torch). Nothing read runs
code: finest.tar is opened with `torch.load(weights_only=True)` (tensors, dicts and numbers, which
is all text-to-motion saves) and the GloVe pickles with a reader that allows no global but NumPy's
array reconstruction (scripts/safe_pickle.py); a file that asks for more is refused, exit 1.
Exit 1 also names a missing or malformed input.

Usage: t2m_to_safetensors.py --t2m CHECKPOINTS/t2m --glove GLOVE_DIR --out EVAL_DIR
"""
import argparse
import hashlib
import json
import os
import pickle
import sys

import safe_pickle

import numpy as np

FORMAT, VERSION = "tpp-t2m-evaluator", 1
ENCODERS = ("movement_encoder", "motion_encoder", "text_encoder")


def fail(msg):
    print(f"t2m_to_safetensors: {msg}", file=sys.stderr)
    sys.exit(1)


def sha256(data):
    return hashlib.sha256(data).hexdigest()


def read(path):
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError as e:
        fail(f"cannot read {path}: {e.strerror}")


def load_checkpoint(path):
    """The three encoder state dicts of finest.tar, as float32 NumPy arrays."""
    try:
        import torch
    except ImportError:
        fail("opening finest.tar needs torch (pip install torch)")
    try:
        # weights_only: tensors, dicts, lists and numbers only; a pickled object that would run
        # code is refused by torch before anything of it runs.
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        # torch's own text suggests weights_only=False; name only what the file asked for.
        asked = [l for l in str(e).splitlines() if "GLOBAL" in l or "global" in l]
        fail(f"{path} holds more than weights and numbers (it may run code), refused without "
             f"running it{': ' + asked[0].strip() if asked else ''}")
    if not isinstance(ck, dict):
        fail(f"{path} is not a checkpoint dict (a {type(ck).__name__})")
    missing = [k for k in ENCODERS if k not in ck]
    if missing:
        fail(f"{path} has no {', '.join(missing)} (keys: {', '.join(map(str, ck))})")
    return {k: {n: t.detach().cpu().numpy() for n, t in ck[k].items()} for k in ENCODERS}


def convert(state_dicts, words_idx, vectors_npy, mean_npy, std_npy, sources, out):
    """Writes the evaluator folder `out` from plain values: `state_dicts` (encoder → name →
    array), `words_idx` (word → row), the three .npy files' bytes, and `sources` (name →
    sha256 of each input read)."""
    from safetensors.numpy import save_file

    if os.path.exists(out) and os.listdir(out):
        fail(f"--out {out} is not empty")
    os.makedirs(out, exist_ok=True)
    files = {}

    def put(name, data):
        with open(os.path.join(out, name), "wb") as f:
            f.write(data)
        files[name] = sha256(data)

    for enc in ENCODERS:
        tensors = {n: np.ascontiguousarray(a, dtype=np.float32) for n, a in state_dicts[enc].items()}
        path = os.path.join(out, f"{enc}.safetensors")
        save_file(tensors, path)
        files[f"{enc}.safetensors"] = sha256(read(path))
    if not all(isinstance(w, str) and isinstance(r, int) for w, r in words_idx.items()):
        fail("our_vab_idx.pkl is not a map of words to rows")
    put("glove_words.json", json.dumps(words_idx, ensure_ascii=False, sort_keys=True).encode())
    put("glove_vectors.npy", vectors_npy)
    put("mean.npy", mean_npy)
    put("std.npy", std_npy)
    manifest = {"format": FORMAT, "version": VERSION, "files": files, "sources": sources}
    with open(os.path.join(out, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=2, sort_keys=True)
        f.write("\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--t2m", required=True, help="checkpoints/t2m of text-to-motion")
    ap.add_argument("--glove", required=True, help="the folder of our_vab_*")
    ap.add_argument("--out", required=True, help="the evaluator folder to write")
    a = ap.parse_args()
    src = {
        "finest.tar": os.path.join(a.t2m, "text_mot_match", "model", "finest.tar"),
        "mean.npy": os.path.join(a.t2m, "Comp_v6_KLD01", "meta", "mean.npy"),
        "std.npy": os.path.join(a.t2m, "Comp_v6_KLD01", "meta", "std.npy"),
        "our_vab_data.npy": os.path.join(a.glove, "our_vab_data.npy"),
        "our_vab_idx.pkl": os.path.join(a.glove, "our_vab_idx.pkl"),
        "our_vab_words.pkl": os.path.join(a.glove, "our_vab_words.pkl"),
    }
    data = {k: read(p) for k, p in src.items()}
    sources = {k: sha256(v) for k, v in data.items()}
    # WordVectorizer's vocabulary: the words of our_vab_words.pkl, at their rows in the index.
    def unpickle(name):
        try:
            return safe_pickle.loads(data[name])
        except pickle.UnpicklingError as e:
            fail(f"{src[name]}: {e}")
        except Exception as e:  # a truncated or foreign file
            fail(f"{src[name]} is not a pickle of plain data: {e}")

    idx = unpickle("our_vab_idx.pkl")
    words = unpickle("our_vab_words.pkl")
    if not isinstance(idx, dict) or not isinstance(words, list):
        fail(f"{a.glove}: our_vab_idx.pkl must hold a dict and our_vab_words.pkl a list")
    unknown = [w for w in words if w not in idx]
    if unknown:
        fail(f"our_vab_idx.pkl has no row for {len(unknown)} words of our_vab_words.pkl ({unknown[:3]})")
    words_idx = {str(w): int(idx[w]) for w in words}
    convert(load_checkpoint(src["finest.tar"]), words_idx, data["our_vab_data.npy"],
            data["mean.npy"], data["std.npy"], sources, a.out)
    print(f"t2m_to_safetensors: wrote {a.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
