#!/usr/bin/env python3
"""A small random-weight T5 encoder in the Hugging Face layout, and an independent numpy forward
pass over it, for the T5 text-encoder test.

Writes OUT_DIR/config.json (T5Config fields), the weights (model.safetensors, or N shards and a
model.safetensors.index.json; float32 or bfloat16; optionally with decoder tensors that an
encoder must skip) written by hand (8-byte header length, JSON header, raw little-endian data),
and a T5-style tokenizer.json (Unigram, Metaspace, `$A </s>` post-processor; <pad>=0, </s>=1,
<unk>=2) trained here on a few sentences. Then prints JSON {ids, hidden, pooled}: each caption
alone, unpadded, the way Hugging Face's T5EncoderModel computes it (RMS norm, no attention
scaling, bidirectional bucketed relative position bias from block 0, relu or gated gelu_new).

Usage: t5_reference.py OUT_DIR [--ff gated-gelu|relu] [--dtype f32|bf16] [--shards N]
                       [--decoder] -- CAPTION...
"""
import argparse
import json
import math
import os
import struct
import sys

import ml_dtypes
import numpy as np
from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers

CORPUS = [
    "a person raises the left arm", "a person raises the right arm", "someone squats down",
    "a man walks forward slowly", "a woman turns around and sits down on a chair",
    "the person jumps up and down", "someone waves with both hands", "a child runs in a circle",
    "he kicks with the right leg", "she bends forward and touches her toes",
]


def tokenizer():
    tok = Tokenizer(models.Unigram())
    tok.normalizer = normalizers.Sequence([normalizers.NFKC(), normalizers.Replace("  ", " ")])
    tok.pre_tokenizer = pre_tokenizers.Metaspace(replacement="\u2581", prepend_scheme="always")
    tok.decoder = decoders.Metaspace(replacement="\u2581", prepend_scheme="always")
    trainer = trainers.UnigramTrainer(vocab_size=120, special_tokens=["<pad>", "</s>", "<unk>"],
                                      unk_token="<unk>")
    tok.train_from_iterator(CORPUS, trainer)
    eos = tok.token_to_id("</s>")
    tok.post_processor = processors.TemplateProcessing(single="$A </s>", pair="$A </s> $B </s>",
                                                       special_tokens=[("</s>", eos)])
    return tok


def write_safetensors(path, tensors, dtype):
    header, blobs, offset = {}, [], 0
    for name, a in tensors.items():
        raw = a.astype(ml_dtypes.bfloat16 if dtype == "bf16" else "<f4").tobytes()
        header[name] = {"dtype": "BF16" if dtype == "bf16" else "F32", "shape": list(a.shape),
                        "data_offsets": [offset, offset + len(raw)]}
        blobs.append(raw)
        offset += len(raw)
    h = json.dumps(header).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for b in blobs:
            f.write(b)


def bucket(rel, num_buckets, max_distance):
    """Hugging Face's bidirectional _relative_position_bucket, in float32 like torch."""
    num_buckets //= 2
    ret = (rel > 0).astype(np.int64) * num_buckets
    n = np.abs(rel)
    max_exact = num_buckets // 2
    with np.errstate(divide="ignore", invalid="ignore"):
        large = max_exact + (np.log(n.astype(np.float32) / np.float32(max_exact))
                             / np.float32(math.log(max_distance / max_exact))
                             * np.float32(num_buckets - max_exact)).astype(np.int64)
    large = np.minimum(large, num_buckets - 1)
    return ret + np.where(n < max_exact, n, large)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--ff", default="gated-gelu")
    ap.add_argument("--dtype", default="f32")
    ap.add_argument("--shards", type=int, default=1)
    ap.add_argument("--decoder", action="store_true")
    argv = sys.argv[1:]
    cut = argv.index("--") if "--" in argv else len(argv)
    a = ap.parse_args(argv[:cut])
    a.captions = argv[cut + 1:]

    tok = tokenizer()
    tok.save(os.path.join(a.out, "tokenizer.json"))
    cfg = dict(model_type="t5", architectures=["T5EncoderModel"], d_model=32, d_kv=6, num_heads=4,
               d_ff=40, num_layers=2, vocab_size=tok.get_vocab_size() + 8,
               relative_attention_num_buckets=8, relative_attention_max_distance=20,
               layer_norm_epsilon=1e-6, feed_forward_proj=a.ff, is_encoder_decoder=True)
    json.dump(cfg, open(os.path.join(a.out, "config.json"), "w"), indent=2)

    rng = np.random.default_rng(7)
    d, inner, ff, heads, dk = cfg["d_model"], 24, cfg["d_ff"], cfg["num_heads"], cfg["d_kv"]
    gated = a.ff.startswith("gated")
    n = lambda *s, std: (rng.standard_normal(s) * std).astype(np.float32)
    w = {"shared.weight": n(cfg["vocab_size"], d, std=1.0)}
    for l in range(cfg["num_layers"]):
        p = f"encoder.block.{l}.layer."
        w[p + "0.layer_norm.weight"] = 1.0 + n(d, std=0.1)
        for m in "qkv":
            w[p + f"0.SelfAttention.{m}.weight"] = n(inner, d, std=d ** -0.5)
        w[p + "0.SelfAttention.o.weight"] = n(d, inner, std=inner ** -0.5)
        if l == 0:
            w[p + "0.SelfAttention.relative_attention_bias.weight"] = n(8, heads, std=1.0)
        w[p + "1.layer_norm.weight"] = 1.0 + n(d, std=0.1)
        for m in (["wi_0", "wi_1"] if gated else ["wi"]):
            w[p + f"1.DenseReluDense.{m}.weight"] = n(ff, d, std=d ** -0.5)
        w[p + "1.DenseReluDense.wo.weight"] = n(d, ff, std=ff ** -0.5)
    w["encoder.final_layer_norm.weight"] = 1.0 + n(d, std=0.1)
    if a.decoder:  # a full T5ForConditionalGeneration checkpoint: decoder tensors to skip
        w["decoder.block.0.layer.0.SelfAttention.q.weight"] = n(inner, d, std=1.0)
        w["lm_head.weight"] = n(cfg["vocab_size"], d, std=1.0)
    # What the reference computes with: the weights as stored.
    if a.dtype == "bf16":
        w = {k: v.astype(ml_dtypes.bfloat16).astype(np.float32) for k, v in w.items()}

    names = list(w)
    if a.shards == 1:
        write_safetensors(os.path.join(a.out, "model.safetensors"), w, a.dtype)
    else:
        weight_map = {}
        for s in range(a.shards):
            part = names[s::a.shards]
            fname = f"model-{s + 1:05d}-of-{a.shards:05d}.safetensors"
            write_safetensors(os.path.join(a.out, fname), {k: w[k] for k in part}, a.dtype)
            weight_map.update({k: fname for k in part})
        json.dump({"metadata": {}, "weight_map": weight_map},
                  open(os.path.join(a.out, "model.safetensors.index.json"), "w"))

    W = {k: v.astype(np.float64) for k, v in w.items()}
    eps = cfg["layer_norm_epsilon"]
    rms = lambda x, g: x / np.sqrt((x ** 2).mean(-1, keepdims=True) + eps) * g
    gelu_new = lambda x: 0.5 * x * (1 + np.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x ** 3)))
    act = gelu_new if a.ff == "gated-gelu" else (lambda x: np.maximum(x, 0))
    out = {"ids": [], "hidden": [], "pooled": []}
    tok.no_truncation()
    tok.enable_truncation(64)
    for text in a.captions:
        ids = tok.encode(text).ids
        L = len(ids)
        x = W["shared.weight"][ids]
        pos = np.arange(L)
        b = bucket(pos[None, :] - pos[:, None], 8, 20)
        bias = W["encoder.block.0.layer.0.SelfAttention.relative_attention_bias.weight"][b]
        bias = bias.transpose(2, 0, 1)  # heads, q, k
        for l in range(cfg["num_layers"]):
            p = f"encoder.block.{l}.layer."
            h = rms(x, W[p + "0.layer_norm.weight"])
            q, k, v = (
                (h @ W[p + f"0.SelfAttention.{m}.weight"].T).reshape(L, heads, dk).transpose(1, 0, 2)
                for m in "qkv")
            s = q @ k.transpose(0, 2, 1) + bias
            s = np.exp(s - s.max(-1, keepdims=True))
            s /= s.sum(-1, keepdims=True)
            ctx = (s @ v).transpose(1, 0, 2).reshape(L, inner)
            x = x + ctx @ W[p + "0.SelfAttention.o.weight"].T
            h = rms(x, W[p + "1.layer_norm.weight"])
            if gated:
                hid = act(h @ W[p + "1.DenseReluDense.wi_0.weight"].T) * (
                    h @ W[p + "1.DenseReluDense.wi_1.weight"].T)
            else:
                hid = act(h @ W[p + "1.DenseReluDense.wi.weight"].T)
            x = x + hid @ W[p + "1.DenseReluDense.wo.weight"].T
        x = rms(x, W["encoder.final_layer_norm.weight"])
        out["ids"].append(ids)
        out["hidden"].append(x.tolist())
        out["pooled"].append(x.mean(0).tolist())
    print(json.dumps(out))


if __name__ == "__main__":
    main()
