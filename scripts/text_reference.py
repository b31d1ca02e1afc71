#!/usr/bin/env python3
"""An independent BERT forward pass in numpy, for the text-encoder test: reads model.safetensors
by hand (header + raw float32), tokenises with the Python `tokenizers` library, and prints JSON
{ids, hidden, pooled} (pooled = mean over real tokens, L2-normalised, as sentence-transformers
pools all-MiniLM-L6-v2).

Usage: text_reference.py MODEL_DIR CAPTION...
"""
import json
import math
import os
import struct
import sys

import numpy as np
from tokenizers import Tokenizer


def load(path):
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        blob = f.read()
    out = {}
    for name, meta in header.items():
        if name == "__metadata__" or meta["dtype"] != "F32":
            continue
        a, b = meta["data_offsets"]
        out[name] = np.frombuffer(blob[a:b], dtype="<f4").reshape(meta["shape"]).astype(np.float64)
    return out


def layer_norm(x, g, b, eps):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * g + b


def gelu(x):
    erf = np.vectorize(math.erf)
    return 0.5 * x * (1.0 + erf(x / math.sqrt(2.0)))


def main():
    d = sys.argv[1]
    texts = sys.argv[2:]
    cfg = json.load(open(os.path.join(d, "config.json")))
    w = load(os.path.join(d, "model.safetensors"))
    tok = Tokenizer.from_file(os.path.join(d, "tokenizer.json"))
    tok.no_padding()
    tok.enable_truncation(64)
    eps = cfg.get("layer_norm_eps", 1e-12)
    H, heads = cfg["hidden_size"], cfg["num_attention_heads"]
    dh = H // heads
    ids_all, hidden_all, pooled_all = [], [], []
    for text in texts:
        ids = tok.encode(text).ids
        n = len(ids)
        x = w["embeddings.word_embeddings.weight"][ids] + w["embeddings.position_embeddings.weight"][:n] \
            + w["embeddings.token_type_embeddings.weight"][0]
        x = layer_norm(x, w["embeddings.LayerNorm.weight"], w["embeddings.LayerNorm.bias"], eps)
        for l in range(cfg["num_hidden_layers"]):
            p = f"encoder.layer.{l}."
            lin = lambda v, name: v @ w[p + name + ".weight"].T + w[p + name + ".bias"]
            q = lin(x, "attention.self.query").reshape(n, heads, dh).transpose(1, 0, 2)
            k = lin(x, "attention.self.key").reshape(n, heads, dh).transpose(1, 0, 2)
            v = lin(x, "attention.self.value").reshape(n, heads, dh).transpose(1, 0, 2)
            s = q @ k.transpose(0, 2, 1) / math.sqrt(dh)
            s = np.exp(s - s.max(-1, keepdims=True))
            s = s / s.sum(-1, keepdims=True)
            ctx = (s @ v).transpose(1, 0, 2).reshape(n, H)
            a = layer_norm(lin(ctx, "attention.output.dense") + x, w[p + "attention.output.LayerNorm.weight"],
                           w[p + "attention.output.LayerNorm.bias"], eps)
            f = lin(gelu(lin(a, "intermediate.dense")), "output.dense")
            x = layer_norm(f + a, w[p + "output.LayerNorm.weight"], w[p + "output.LayerNorm.bias"], eps)
        mean = x.mean(0)
        ids_all.append(ids)
        hidden_all.append(x.tolist())
        pooled_all.append((mean / max(np.linalg.norm(mean), 1e-12)).tolist())
    json.dump({"ids": ids_all, "hidden": hidden_all, "pooled": pooled_all}, sys.stdout)


if __name__ == "__main__":
    main()
