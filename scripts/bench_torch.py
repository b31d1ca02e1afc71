#!/usr/bin/env python3
"""The PyTorch yardstick for `cargo bench -p train --bench train_step` (and, with `--motion`,
`motion_step`: the same network with its temporal convolutions and rotary temporal attention,
parameter counts equal to the Rust bench's): the same pose U-Net
(train/src/unet.rs: 1x1 conv residual blocks with GroupNorm/SiLU and scale-shift conditioning,
cross-attention to 16 text tokens of 384, skips, 2 x 135 outputs) trained with AdamW at batch
256 on the same number of CPU threads, at the same two sizes. Prints parameter counts (which
must equal the Rust bench's, as a check that the networks are the same), s/step, samples/s and
model GFLOP/s with the same FLOP count.

`cargo bench -p train --bench train_step` runs it beside tpp's step (with the set-up's Python,
which has torch) and prints the ratio; by hand:
    .cache/venv/bin/python scripts/bench_torch.py [--threads 2] [--steps 4] [--json]
"""
import argparse
import json
import math
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

BATCH, TOKENS, TEXT = 256, 16, 384


class Res(nn.Module):
    def __init__(self, cin, cout, temb, groups):
        super().__init__()
        self.norm1 = nn.GroupNorm(groups, cin)
        self.conv1 = nn.Conv2d(cin, cout, 1)
        self.emb = nn.Linear(temb, 2 * cout)
        self.norm2 = nn.GroupNorm(groups, cout)
        self.conv2 = nn.Conv2d(cout, cout, 1)
        nn.init.zeros_(self.conv2.weight)
        self.skip = nn.Conv2d(cin, cout, 1) if cin != cout else None

    def forward(self, x, emb, hook=lambda kind, h: h):
        h = hook("conv", self.conv1(F.silu(self.norm1(x))))
        scale, shift = self.emb(F.silu(emb))[:, :, None, None].chunk(2, dim=1)
        h = hook("conv", self.conv2(F.silu(self.norm2(h) * (scale + 1) + shift)))
        return (hook("conv", self.skip(x)) if self.skip is not None else x) + h


class Attn(nn.Module):
    def __init__(self, ch, heads, groups):
        super().__init__()
        self.norm = nn.GroupNorm(groups, ch)
        self.attn = nn.MultiheadAttention(ch, heads, kdim=TEXT, vdim=TEXT, batch_first=True)

    def forward(self, x, tokens, pad, frames=1, hook=lambda kind, h: h):
        bf, c = x.shape[:2]
        q = self.norm(x).reshape(bf // frames, frames, c)  # each frame asks its motion's text
        a, _ = self.attn(q, tokens, tokens, key_padding_mask=pad, need_weights=False)
        return hook("attn", x + a.reshape(bf, c, 1, 1))


class UNet(nn.Module):
    def __init__(self, widths, blocks, heads, groups=8, pose=135):
        super().__init__()
        w0 = widths[0]
        self.w0, temb = w0, 4 * w0
        self.time1, self.time2 = nn.Linear(w0, temb), nn.Linear(temb, temb)
        self.text_pool = nn.Linear(TEXT, temb)
        self.input = nn.Conv2d(pose, w0, 1)
        self.down, skips, ch = nn.ModuleList(), [], w0
        for w in widths:
            for _ in range(blocks):
                self.down.append(nn.ModuleList([Res(ch, w, temb, groups), Attn(w, heads, groups)]))
                ch = w
                skips.append(ch)
        self.mid = nn.ModuleList([Res(ch, ch, temb, groups), Attn(ch, heads, groups),
                                  Res(ch, ch, temb, groups)])
        self.up = nn.ModuleList()
        for w in reversed(widths):
            for _ in range(blocks):
                self.up.append(nn.ModuleList([Res(ch + skips.pop(), w, temb, groups),
                                              Attn(w, heads, groups)]))
                ch = w
        self.out = nn.Conv2d(ch, 2 * pose, 1)
        # InputSkip: g(emb) * (W x + b) added to the head's output, before its hook.
        self.skip_proj, self.skip_gain = nn.Linear(pose, 2 * pose), nn.Linear(temb, 2 * pose)
        nn.init.zeros_(self.skip_gain.weight)
        nn.init.zeros_(self.skip_gain.bias)

    def forward(self, x, t, tokens, pad, pooled, frames=1, hook=lambda kind, h: h):
        half = self.w0 // 2
        freq = torch.exp(-math.log(10000) * torch.arange(half) / half)
        arg = t[:, None].float() * freq[None]
        emb = self.time2(F.silu(self.time1(torch.cat([arg.cos(), arg.sin()], 1)))) \
            + self.text_pool(pooled)
        emb = emb.repeat_interleave(frames, 0)  # per motion -> per frame
        skip = self.skip_gain(F.silu(emb)) * self.skip_proj(x)
        h = hook("conv", self.input(x[:, :, None, None]))
        hs = []
        for res, attn in self.down:
            h = attn(res(h, emb, hook), tokens, pad, frames, hook)
            hs.append(h)
        h = self.mid[2](self.mid[1](self.mid[0](h, emb, hook), tokens, pad, frames, hook), emb, hook)
        for res, attn in self.up:
            h = attn(res(torch.cat([h, hs.pop()], 1), emb, hook), tokens, pad, frames, hook)
        return hook("conv", self.out(F.silu(h)) + skip[:, :, None, None]).flatten(1)


class TemporalConv(nn.Module):
    """train/src/motion/model.rs TemporalConv: kernel 3 over frames, the identity at first."""

    def __init__(self, c):
        super().__init__()
        self.conv = nn.Conv1d(c, c, 3, padding=1)
        with torch.no_grad():
            self.conv.weight.zero_()
            self.conv.bias.zero_()
            self.conv.weight[range(c), range(c), 1] = 1.0

    def forward(self, h, frames):
        bf, c = h.shape[:2]
        x = h.reshape(bf // frames, frames, c).transpose(1, 2)
        return self.conv(x).transpose(1, 2).reshape(bf, c, 1, 1)


class TemporalAttention(nn.Module):
    """TemporalAttention: pre-normed self-attention over frames with rotary positions."""

    def __init__(self, c, heads, groups, base=10000.0):
        super().__init__()
        self.norm = nn.GroupNorm(groups, c)
        self.q, self.k, self.v, self.o = (nn.Linear(c, c) for _ in range(4))
        nn.init.zeros_(self.o.weight)
        nn.init.zeros_(self.o.bias)
        self.heads, self.base = heads, base

    def rope(self, t):
        b, h, f, d = t.shape
        theta = self.base ** (-2.0 * torch.arange(d // 2) / d)
        a = torch.arange(f)[:, None] * theta[None]  # [F, d/2]
        cos, sin = a.cos().repeat_interleave(2, 1), a.sin().repeat_interleave(2, 1)
        pairs = t.reshape(b, h, f, d // 2, 2)
        rot = torch.stack([-pairs[..., 1], pairs[..., 0]], -1).reshape(b, h, f, d)
        return t * cos + rot * sin

    def forward(self, h, frames):
        bf, c = h.shape[:2]
        b, hd = bf // frames, c // self.heads
        n = self.norm(h).reshape(b, frames, c)
        split = lambda z: z.reshape(b, frames, self.heads, hd).transpose(1, 2)
        q, k, v = self.rope(split(self.q(n))), self.rope(split(self.k(n))), split(self.v(n))
        ctx = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(bf, c)
        return h + self.o(ctx).reshape(bf, c, 1, 1)


class MotionUNet(nn.Module):
    """The stage-1 U-Net on every frame with a temporal convolution after each 1x1 convolution
    and a temporal attention after each cross-attention block, in forward order (as Sites)."""

    def __init__(self, widths, blocks, heads, groups=8):
        super().__init__()
        self.spatial = UNet(widths, blocks, heads, groups)
        convs, attns = [], []
        probe = lambda kind, h: (convs if kind == "conv" else attns).append(h.shape[1]) or h
        with torch.no_grad():
            self.spatial(torch.zeros(1, 135), torch.zeros(1, dtype=torch.long),
                         torch.zeros(1, 1, TEXT), torch.zeros(1, 1, dtype=torch.bool),
                         torch.zeros(1, TEXT), 1, probe)
        self.convs = nn.ModuleList(TemporalConv(c) for c in convs)
        self.attns = nn.ModuleList(TemporalAttention(c, heads, groups) for c in attns)

    def forward(self, x, t, tokens, pad, pooled, frames):
        it = {"conv": iter(self.convs), "attn": iter(self.attns)}
        hook = lambda kind, h: next(it[kind])(h, frames)
        return self.spatial(x, t, tokens, pad, pooled, frames, hook)


def forward_macs(widths, blocks, pose=135, tokens=TOKENS):
    """The same count as PoseUNetConfig::forward_macs."""
    w0 = widths[0]
    temb = 4 * w0
    res = lambda cin, cout: cin * cout + temb * 2 * cout + cout * cout + (cin * cout if cin != cout else 0)
    attn = lambda ch: 2 * ch * ch + 2 * tokens * TEXT * ch + 2 * tokens * ch
    macs = w0 * temb + temb * temb + TEXT * temb + pose * w0
    ch, skips = w0, []
    for w in widths:
        for _ in range(blocks):
            macs += res(ch, w) + attn(w)
            ch = w
            skips.append(ch)
    macs += 2 * res(ch, ch) + attn(ch)
    for w in reversed(widths):
        for _ in range(blocks):
            macs += res(ch + skips.pop(), w) + attn(w)
            ch = w
    # InputSkip: the projection per pose, the gain per sample.
    return macs + ch * 2 * pose + pose * 2 * pose + temb * 2 * pose


def seconds_per_step(net, x, loss_inputs, steps):
    """The steady-state seconds of one AdamW step of `net` on the v MSE plus a bound-like term
    on the variance half (elementwise; both halves get gradients, as in the hybrid loss), with
    gradient clipping and an EMA of the weights as tpp's step has, after one warm-up step.
    `loss_inputs()` gives the forward's arguments after x, t fresh each step."""
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4, weight_decay=0.0)
    params = [p for p in net.parameters()]
    ema = [p.detach().clone() for p in params]

    def step():
        out = net(x, *loss_inputs())
        v, frac = out[:, :135], out[:, 135:]
        loss = F.mse_loss(v, x) + 1e-3 * (torch.sigmoid(frac) - 0.5).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        with torch.no_grad():  # the EMA of the weights, as tpp's step keeps one
            torch._foreach_lerp_(ema, params, 1e-3)

    step()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return (time.perf_counter() - t0) / steps


def motion(a, say, rows):
    """Stage 2 (train/benches/motion_step.rs): batch 32 motions of 64 and 196 frames, as many
    tokens as the bench's caption has (15, `--tokens`), the same loss."""
    batch, tokens = 32, a.tokens
    say(f"PyTorch {torch.__version__}, {a.threads} threads, stage 2, batch {batch} motions, {tokens} tokens x {TEXT}")
    say(f"{'model':<30} {'frames':>6} {'params':>9} {'s/step':>10} {'motions/s':>10}")
    for key, name, widths, blocks, heads in [("tiny", "tiny (128,256 x 1)", [128, 256], 1, 4),
                                             ("base", "base (256,512,1024 x 2)", [256, 512, 1024], 2, 8)]:
        if key not in a.sizes.split(","):
            continue
        net = MotionUNet(widths, blocks, heads)
        params = sum(p.numel() for p in net.parameters())
        for frames in (64, 196):
            x = torch.randn(batch * frames, 135)
            tok = torch.randn(batch, tokens, TEXT)
            pad = torch.zeros(batch, tokens, dtype=torch.bool)
            pooled = torch.randn(batch, TEXT)
            inputs = lambda: (torch.randint(0, 1000, (batch,)), tok, pad, pooled, frames)
            s = seconds_per_step(net, x, inputs, a.steps)
            say(f"{name:<30} {frames:>6} {params / 1e6:>8.1f}M {s:>10.3f} {batch / s:>10.2f}")
            rows.append([f"{key}-{frames}", batch / s, params])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--json", action="store_true",
                    help="print [[model, samples/s, parameters], ...] on stdout instead of the table")
    ap.add_argument("--motion", action="store_true",
                    help="stage 2 (motion_step's network) instead of stage 1")
    ap.add_argument("--sizes", default="tiny,base", help="tiny, base or both")
    ap.add_argument("--tokens", type=int, default=15, help="with --motion: caption tokens")
    a = ap.parse_args()
    say = (lambda *x: None) if a.json else print
    rows = []
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    if a.motion:
        motion(a, say, rows)
        if a.json:
            print(json.dumps(rows))
        return
    say(f"PyTorch {torch.__version__}, {a.threads} threads, batch {BATCH}, {TOKENS} tokens x {TEXT}")
    say(f"{'model':<34} {'params':>9} {'s/step':>10} {'samples/s':>10} {'GFLOP/s':>12}")
    for key, name, widths, blocks, heads in [
            ("tiny", "tiny (128,256 x 1)", [128, 256], 1, 4),
            ("base", "base (256,512,1024 x 2)", [256, 512, 1024], 2, 8)]:
        if key not in a.sizes.split(","):
            continue
        net = UNet(widths, blocks, heads)
        x = torch.randn(BATCH, 135)
        tokens = torch.randn(BATCH, TOKENS, TEXT)
        pad = torch.zeros(BATCH, TOKENS, dtype=torch.bool)
        pooled = torch.randn(BATCH, TEXT)
        inputs = lambda: (torch.randint(0, 1000, (BATCH,)), tokens, pad, pooled)
        s = seconds_per_step(net, x, inputs, a.steps)
        params = sum(p.numel() for p in net.parameters())
        flops = 3 * 2 * forward_macs(widths, blocks) * BATCH / s
        say(f"{name:<34} {params / 1e6:>8.1f}M {s:>10.3f} {BATCH / s:>10.1f} {flops / 1e9:>12.1f}")
        rows.append([key, BATCH / s, params])
    if a.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
