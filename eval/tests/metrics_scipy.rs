//! The metrics against a direct NumPy/SciPy computation (the reference's `utils/metrics.py`
//! formulas: `scipy.linalg.sqrtm` for FID, `argsort` ranks for R-precision) on fixed embeddings.

mod common;

use std::path::Path;
use std::process::Command;

use dataset::npz::{Array, npy};
use dataset::rng::Rng;
use eval::EMBEDDING;
use eval::embed::Embedding;
use eval::metrics;

const REFERENCE: &str = r#"
import sys, json, numpy as np
from scipy import linalg
a, b = np.load(sys.argv[1]).astype(np.float64), np.load(sys.argv[2]).astype(np.float64)
def stats(x): return x.mean(0), np.cov(x, rowvar=False)
def fid(m1, s1, m2, s2, eps=1e-6):
    covmean, _ = linalg.sqrtm(s1.dot(s2), disp=False)
    if not np.isfinite(covmean).all():
        off = np.eye(s1.shape[0]) * eps
        covmean = linalg.sqrtm((s1 + off).dot(s2 + off))
    if np.iscomplexobj(covmean):
        assert np.allclose(np.diagonal(covmean).imag, 0, atol=1e-3)
        covmean = covmean.real
    d = m1 - m2
    return float(d.dot(d) + np.trace(s1) + np.trace(s2) - 2 * np.trace(covmean))
def top3(t, m):
    d = np.sqrt(-2 * t @ m.T + (t * t).sum(1, keepdims=True) + (m * m).sum(1))
    order = np.argsort(d, axis=1)
    return [int((order[:, :k + 1] == np.arange(32)[:, None]).any(1).sum()) for k in range(3)], d
hits, msum = np.zeros(3, int), 0.0
for s in range(0, len(a) // 32 * 32, 32):
    h, d = top3(a[s:s + 32], b[s:s + 32])
    hits += h
    msum += float(np.trace(d))
# One motion for every prompt: every distance in a row ties.
tied, _ = top3(a[:32], np.repeat(b[:1], 32, 0))
print(json.dumps({"fid": fid(*stats(a), *stats(b)), "self": fid(*stats(a), *stats(a)),
                  "hits": hits.tolist(), "msum": msum, "tied": tied}))
"#;

/// `n` embeddings with correlated coordinates (a random 8-d latent mixed into all 512) and a
/// shift, so the covariances are full and the FID non-trivial.
fn set(n: usize, shift: f32, rng: &mut Rng) -> Vec<Embedding> {
    let mix: Vec<f32> = (0..8 * EMBEDDING).map(|_| rng.normal() * 0.5).collect();
    (0..n)
        .map(|_| {
            let z: Vec<f32> = (0..8).map(|_| rng.normal()).collect();
            let mut e = [0.0; EMBEDDING];
            for (j, v) in e.iter_mut().enumerate() {
                *v = shift
                    + rng.normal()
                    + (0..8).map(|k| z[k] * mix[k * EMBEDDING + j]).sum::<f32>();
            }
            e
        })
        .collect()
}

fn write(path: &Path, s: &[Embedding]) {
    let data: Vec<f32> = s.iter().flatten().copied().collect();
    let shape = [s.len(), EMBEDDING];
    std::fs::write(
        path,
        npy(&Array::F32 {
            shape: &shape,
            data: &data,
        }),
    )
    .expect("write npy");
}

#[test]
fn fid_r_precision_and_mm_dist_equal_the_scipy_reference() {
    let mut rng = Rng(11);
    let (a, b) = (set(640, 0.0, &mut rng), set(640, 0.3, &mut rng));
    let dir = tempfile::tempdir().expect("tmp");
    let (pa, pb) = (dir.path().join("a.npy"), dir.path().join("b.npy"));
    write(&pa, &a);
    write(&pb, &b);
    let o = Command::new(common::python())
        .arg("-c")
        .arg(REFERENCE)
        .args([&pa, &pb])
        .output()
        .expect("python (scripts/setup.sh)");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let want: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    let (sa, sb) = (
        metrics::statistics(&a).expect("stats"),
        metrics::statistics(&b).expect("stats"),
    );
    let fid = metrics::frechet(&sa, &sb).expect("fid");
    let ref_fid = want["fid"].as_f64().expect("fid");
    assert!(
        (fid - ref_fid).abs() < 1e-6 * ref_fid.abs().max(1.0),
        "{fid} vs {ref_fid}"
    );
    let own = metrics::frechet(&sa, &sa).expect("fid");
    assert!(
        own.abs() < 1e-6,
        "a set against itself: {own} (scipy {})",
        want["self"]
    );
    let (mut hits, mut sum) = ([0usize; 3], 0.0);
    for s in (0..a.len() / 32 * 32).step_by(32) {
        let (h, d) = metrics::match_batch(&a[s..s + 32], &b[s..s + 32]);
        for (total, x) in hits.iter_mut().zip(h) {
            *total += x;
        }
        sum += d;
    }
    let ref_hits: Vec<usize> = serde_json::from_value(want["hits"].clone()).expect("hits");
    assert_eq!(hits.to_vec(), ref_hits);
    assert!(hits[2] > 0, "some hits, or the check shows nothing");
    let msum = want["msum"].as_f64().expect("msum");
    assert!((sum - msum).abs() < 1e-6 * msum, "{sum} vs {msum}");
    // The reference's tie rule: the same motion for all 32 prompts.
    let same = vec![b[0]; 32];
    let (tied, _) = metrics::match_batch(&a[..32], &same);
    let ref_tied: Vec<usize> = serde_json::from_value(want["tied"].clone()).expect("tied");
    assert_eq!(
        tied.to_vec(),
        ref_tied,
        "tied distances ranked as the reference does"
    );
}
