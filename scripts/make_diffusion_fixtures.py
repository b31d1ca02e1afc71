#!/usr/bin/env python3
"""Regenerates tests/fixtures/diffusion.json: reference values of the diffusion maths, computed
with numpy in float64 straight from the formulas of Improved DDPM (Nichol & Dhariwal 2021,
eqs. 10-17 and the cosine schedule) and v-prediction (Salimans & Ho 2022), and scipy's
norm.logpdf for the continuous NLL. The Rust tests in train/src/diffusion.rs compare against it."""
import json
import math
import os

import numpy as np
from scipy.stats import norm

T = 1000
s = 0.008
ts = np.arange(T + 1) / T
abar = np.cos((ts + s) / (1 + s) * math.pi / 2) ** 2
betas = np.minimum(1 - abar[1:] / abar[:-1], 0.999)
alphas = 1 - betas
ac = np.cumprod(alphas)
ac_prev = np.append(1.0, ac[:-1])
post_var = betas * (1 - ac_prev) / (1 - ac)
post_logvar = np.log(np.append(post_var[1], post_var[1:]))
coef1 = betas * np.sqrt(ac_prev) / (1 - ac)
coef2 = (1 - ac_prev) * np.sqrt(alphas) / (1 - ac)

rng = np.random.default_rng(11)
B, D = 4, 5
t = np.array([0, 1, 500, 999])
x0 = rng.normal(size=(B, D))
noise = rng.normal(size=(B, D))
col = lambda a: a[t][:, None]
xt = np.sqrt(col(ac)) * x0 + np.sqrt(1 - col(ac)) * noise
v = np.sqrt(col(ac)) * noise - np.sqrt(1 - col(ac)) * x0
pmean = col(coef1) * x0 + col(coef2) * xt
plogvar = np.broadcast_to(col(post_logvar), (B, D))

m1, m2 = rng.normal(size=(B, D)), rng.normal(size=(B, D))
lv1, lv2 = rng.normal(size=(B, D)) * 0.5 - 1, rng.normal(size=(B, D)) * 0.5 - 1
kl = 0.5 * (-1.0 + lv2 - lv1 + np.exp(lv1 - lv2) + (m1 - m2) ** 2 * np.exp(-lv2))
nll = -norm.logpdf(x0, loc=m1, scale=np.exp(0.5 * lv1))
raw_var = np.tanh(rng.normal(size=(B, D)))
frac = (raw_var + 1) / 2
model_logvar = frac * np.log(col(betas)) + (1 - frac) * col(post_logvar)
guided = m1 + 3.0 * (m2 - m1)

# The hybrid loss for a made-up model output: v prediction, then the raw variance.
v_pred = v + 0.1 * rng.normal(size=(B, D))
model_out = np.concatenate([v_pred, raw_var], axis=1)
mse = ((v_pred - v) ** 2).mean(axis=1)
x0_hat = np.sqrt(col(ac)) * xt - np.sqrt(1 - col(ac)) * v_pred
mmean = col(coef1) * x0_hat + col(coef2) * xt
kl_t = 0.5 * (-1.0 + model_logvar - plogvar + np.exp(plogvar - model_logvar)
              + (pmean - mmean) ** 2 * np.exp(-model_logvar)).mean(axis=1) / math.log(2)
nll_t = (-norm.logpdf(x0, loc=mmean, scale=np.exp(0.5 * model_logvar))).mean(axis=1) / math.log(2)
vb = np.where(t == 0, nll_t, kl_t)
weight = T / 1000.0
loss = (mse + weight * vb).mean()

sched_t = [0, 1, 2, 10, 250, 500, 998, 999]
out = {
    "schedule_t": sched_t,
    "betas": betas[sched_t].tolist(), "alphas_cumprod": ac[sched_t].tolist(),
    "posterior_variance": post_var[sched_t].tolist(),
    "posterior_log_variance_clipped": post_logvar[sched_t].tolist(),
    "posterior_mean_coef1": coef1[sched_t].tolist(), "posterior_mean_coef2": coef2[sched_t].tolist(),
    "t": t.tolist(), "x0": x0.tolist(), "noise": noise.tolist(), "xt": xt.tolist(), "v": v.tolist(),
    "posterior_mean": pmean.tolist(), "posterior_log_var": plogvar.tolist(),
    "m1": m1.tolist(), "m2": m2.tolist(), "lv1": lv1.tolist(), "lv2": lv2.tolist(),
    "kl": kl.tolist(), "nll": nll.tolist(), "raw_var": raw_var.tolist(),
    "model_log_var": model_logvar.tolist(), "guided_w3": guided.tolist(),
    "model_out": model_out.tolist(), "loss_mse": float(mse.mean()), "loss_vb": float(vb.mean()),
    "loss": float(loss),
}
path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "fixtures", "diffusion.json")
with open(path, "w") as f:
    json.dump(out, f, indent=1)
    f.write("\n")
