//! The metrics of text-to-motion's `utils/metrics.py` and `final_evaluations.py`, in f64 over
//! the evaluator's embeddings: R-precision (top 1–3) and MM-Dist ("matching score") per batch
//! of 32, FID, Diversity, MultiModality, and the mean ± 1.96·σ/√n over replications.
//!
//! FID's `sqrtm(Σ1·Σ2)` is computed as `sqrtm(√Σ1 · Σ2 · √Σ1)`, whose trace is the same (the two
//! products are similar) but which is symmetric, so a symmetric eigen-decomposition gives it in
//! f64 without the complex Schur form of `scipy.linalg.sqrtm`. The reference's two numerical
//! rules carry over: a non-finite result is retried with 1e-6 added to both diagonals, and an
//! eigenvalue below zero is dropped only when its square root's imaginary part is below 1e-3
//! (the reference's tolerance on `sqrtm`'s imaginary part), else the FID is an error.

use nalgebra::{DMatrix, DVector};

use crate::Error;
use crate::embed::Embedding;

/// Euclidean distances `[a.len(), b.len()]`, row-major, as `euclidean_distance_matrix`.
pub fn distances(a: &[Embedding], b: &[Embedding]) -> Vec<f64> {
    let mut d = Vec::with_capacity(a.len() * b.len());
    for x in a {
        for y in b {
            let s: f64 = x
                .iter()
                .zip(y)
                .map(|(&p, &q)| (f64::from(p) - f64::from(q)).powi(2))
                .sum();
            d.push(s.sqrt());
        }
    }
    d
}

/// One batch's R-precision hits (how many texts have their own motion among the k nearest,
/// k = 1, 2, 3) and the sum of text-to-own-motion distances (MM-Dist's numerator).
pub fn match_batch(texts: &[Embedding], motions: &[Embedding]) -> ([usize; 3], f64) {
    let n = texts.len().min(motions.len());
    let d = distances(&texts[..n], &motions[..n]);
    let mut hits = [0usize; 3];
    let mut sum = 0.0;
    for i in 0..n {
        let row = &d[i * n..(i + 1) * n];
        let own = row[i];
        sum += own;
        // The rank of its own motion in the reference's `np.argsort`, which keeps tied
        // distances in index order: those strictly nearer, and the tied ones before it. (Counting
        // only the strictly nearer ones would score one motion for every prompt as 1.0.)
        let rank = row
            .iter()
            .enumerate()
            .filter(|&(j, &x)| x < own || (x == own && j < i))
            .count();
        for (k, h) in hits.iter_mut().enumerate() {
            if rank <= k {
                *h += 1;
            }
        }
    }
    (hits, sum)
}

/// Mean and covariance (`np.cov(rowvar=False)`, n − 1) of a set of embeddings.
pub fn statistics(set: &[Embedding]) -> Result<(DVector<f64>, DMatrix<f64>), Error> {
    let n = set.len();
    if n < 2 {
        return Err(Error::Metric(format!(
            "FID needs at least 2 motions, got {n}"
        )));
    }
    let dim = set[0].len();
    let x = DMatrix::from_fn(n, dim, |i, j| f64::from(set[i][j]));
    let mean = x.row_mean().transpose();
    let mut c = x;
    for mut row in c.row_iter_mut() {
        row -= mean.transpose();
    }
    let cov = (c.transpose() * &c) / (n as f64 - 1.0);
    Ok((mean, cov))
}

/// The square root of a symmetric positive semi-definite matrix; `Err` names the most negative
/// eigenvalue when one is below the tolerance.
fn sqrt_psd(m: &DMatrix<f64>) -> Result<DMatrix<f64>, f64> {
    let e = m.clone().symmetric_eigen();
    let mut roots = e.eigenvalues.clone();
    for l in roots.iter_mut() {
        if *l < -1e-6 {
            return Err(*l);
        }
        *l = l.max(0.0).sqrt();
    }
    Ok(&e.eigenvectors * DMatrix::from_diagonal(&roots) * e.eigenvectors.transpose())
}

/// `Tr(sqrtm(Σ1·Σ2))` through the symmetric form (see the module doc).
fn trace_sqrt_product(s1: &DMatrix<f64>, s2: &DMatrix<f64>) -> Result<f64, f64> {
    let r1 = sqrt_psd(s1)?;
    let mut m = &r1 * s2 * &r1;
    m = (&m + m.transpose()) * 0.5;
    let e = m.symmetric_eigen();
    let mut t = 0.0;
    for &l in e.eigenvalues.iter() {
        if l < -1e-6 {
            return Err(l);
        }
        t += l.max(0.0).sqrt();
    }
    Ok(t)
}

/// The Fréchet distance between two Gaussians, `‖μ1−μ2‖² + Tr(Σ1 + Σ2 − 2·sqrtm(Σ1·Σ2))`.
pub fn frechet(
    (m1, s1): &(DVector<f64>, DMatrix<f64>),
    (m2, s2): &(DVector<f64>, DMatrix<f64>),
) -> Result<f64, Error> {
    if m1.len() != m2.len() || s1.shape() != s2.shape() {
        return Err(Error::Metric("FID of sets of different widths".into()));
    }
    let diff = (m1 - m2).norm_squared();
    let negative = |l: f64| {
        Error::Metric(format!(
            "FID: sqrtm(Σ1·Σ2) has an imaginary part {:.3e} (eigenvalue {l:.3e}): \
             the covariances are not positive semi-definite",
            (-l).sqrt()
        ))
    };
    let mut tr = trace_sqrt_product(s1, s2).map_err(negative)?;
    if !tr.is_finite() {
        let eye = DMatrix::<f64>::identity(s1.nrows(), s1.ncols()) * 1e-6;
        tr = trace_sqrt_product(&(s1 + &eye), &(s2 + &eye)).map_err(negative)?;
    }
    let fid = diff + s1.trace() + s2.trace() - 2.0 * tr;
    if fid.is_finite() {
        Ok(fid)
    } else {
        Err(Error::Metric(
            "FID is not finite (NaN in the embeddings?)".into(),
        ))
    }
}

/// `k` distinct indices below `n` (`np.random.choice(n, k, replace=False)`), by a partial
/// Fisher-Yates shuffle driven by `below(m)` (uniform in `0..m`).
pub fn choose(n: usize, k: usize, below: &mut dyn FnMut(usize) -> usize) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..n).collect();
    for i in 0..k.min(n) {
        let j = i + below(n - i);
        idx.swap(i, j);
    }
    idx.truncate(k.min(n));
    idx
}

fn distance(a: &Embedding, b: &Embedding) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&p, &q)| (f64::from(p) - f64::from(q)).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// Diversity: the mean distance between `times` pairs drawn from two index sets without
/// replacement; the set must hold more than `times` motions (as the reference asserts).
pub fn diversity(
    set: &[Embedding],
    times: usize,
    below: &mut dyn FnMut(usize) -> usize,
) -> Result<f64, Error> {
    if set.len() <= times || times == 0 {
        return Err(Error::Metric(format!(
            "Diversity over {times} pairs needs more than {times} motions, got {}",
            set.len()
        )));
    }
    let a = choose(set.len(), times, below);
    let b = choose(set.len(), times, below);
    Ok(a.iter()
        .zip(&b)
        .map(|(&i, &j)| distance(&set[i], &set[j]))
        .sum::<f64>()
        / times as f64)
}

/// MultiModality: for each text's motions (`groups`, each of the same size), the mean distance
/// between `times` pairs of its own motions (one pair of index sets for all texts, as the
/// reference draws them).
pub fn multimodality(
    groups: &[Vec<Embedding>],
    times: usize,
    below: &mut dyn FnMut(usize) -> usize,
) -> Result<f64, Error> {
    let per = groups.first().map_or(0, Vec::len);
    if groups.is_empty() || per <= times || groups.iter().any(|g| g.len() != per) {
        return Err(Error::Metric(format!(
            "MultiModality over {times} pairs needs more than {times} motions per text"
        )));
    }
    let a = choose(per, times, below);
    let b = choose(per, times, below);
    let mut s = 0.0;
    for g in groups {
        s += a
            .iter()
            .zip(&b)
            .map(|(&i, &j)| distance(&g[i], &g[j]))
            .sum::<f64>();
    }
    Ok(s / (groups.len() * times) as f64)
}

/// A metric over replications: its mean and the half-width of its 95 % interval,
/// `1.96·σ/√n` with the population σ (`np.std`), as `get_metric_statistics`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Interval {
    /// The mean.
    pub mean: f64,
    /// The half-width.
    pub conf: f64,
}

impl Interval {
    /// Of `values` (at least one).
    pub fn of(values: &[f64]) -> Interval {
        let n = values.len().max(1) as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        Interval {
            mean,
            conf: 1.96 * var.sqrt() / n.sqrt(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn emb(v: &[f32]) -> Embedding {
        let mut e = [0.0; crate::EMBEDDING];
        e[..v.len()].copy_from_slice(v);
        e
    }

    #[test]
    fn r_precision_counts_the_rank_of_each_texts_own_motion() {
        // Motions on a line at 0, 1, 2, 3; text i sits at the position given, so its own
        // motion is at rank: t0 at 0 → 0; t1 at 0.4 → motion 0 nearer → 1; t2 at 0.2 → motions
        // 0 and 1 nearer → 2; t3 at 10 → 0.
        let motions: Vec<Embedding> = [0.0, 1.0, 2.0, 3.0].iter().map(|&x| emb(&[x])).collect();
        let texts: Vec<Embedding> = [0.0, 0.4, 0.2, 10.0].iter().map(|&x| emb(&[x])).collect();
        let (hits, sum) = match_batch(&texts, &motions);
        assert_eq!(hits, [2, 3, 4]);
        assert!((sum - (0.0 + 0.6 + 1.8 + 7.0)).abs() < 1e-6, "{sum}");
    }

    #[test]
    fn r_precision_ranks_tied_motions_in_index_order() {
        // One motion for every prompt: every distance in a row ties, so text i's own motion is
        // at rank i (a stable argsort), and only texts 0, 0–1, 0–2 hit at k = 1, 2, 3.
        let motions = vec![emb(&[1.0, 2.0]); 32];
        let texts: Vec<Embedding> = (0..32).map(|i| emb(&[i as f32, -3.0])).collect();
        let (hits, _) = match_batch(&texts, &motions);
        assert_eq!(hits, [1, 2, 3]);
    }

    #[test]
    fn fid_of_a_set_with_itself_is_zero_and_of_two_gaussians_their_closed_form() {
        // Four points in 2-D: a set against itself.
        let set: Vec<Embedding> = [[0.0, 1.0], [2.0, 0.5], [-1.0, -1.0], [0.5, 3.0]]
            .iter()
            .map(|p| emb(p))
            .collect();
        let st = statistics(&set).expect("stats");
        // (zero dims have zero variance: the PSD square root must cope.)
        assert!(frechet(&st, &st).expect("fid").abs() < 1e-9);
        // Two 2-D Gaussians: Σ1 = diag(4, 1), Σ2 = [[2, 1], [1, 2]]; Tr sqrtm(Σ1Σ2) for a 2×2
        // with positive eigenvalues is sqrt(tr + 2·sqrt(det)).
        let s1 = DMatrix::<f64>::from_row_slice(2, 2, &[4.0, 0.0, 0.0, 1.0]);
        let s2 = DMatrix::<f64>::from_row_slice(2, 2, &[2.0, 1.0, 1.0, 2.0]);
        let m1 = DVector::from_vec(vec![1.0, 2.0]);
        let m2 = DVector::from_vec(vec![-1.0, 0.0]);
        let p: DMatrix<f64> = &s1 * &s2;
        let tr_sqrt: f64 = (p.trace() + 2.0 * p.determinant().sqrt()).sqrt();
        let want = 8.0 + 5.0 + 4.0 - 2.0 * tr_sqrt;
        let got = frechet(&(m1, s1), &(m2, s2)).expect("fid");
        assert!((got - want).abs() < 1e-9, "{got} vs {want}");
        // Not positive semi-definite: an error, not a number.
        let bad = DMatrix::from_row_slice(2, 2, &[1.0, 0.0, 0.0, -1.0]);
        let z = DVector::from_vec(vec![0.0, 0.0]);
        assert!(frechet(&(z.clone(), bad.clone()), &(z, bad)).is_err());
    }

    #[test]
    fn diversity_and_multimodality_average_the_pair_distances() {
        // Points at 0 and 10 alternately: any two distinct draws from the same parity are 0
        // apart, from different ones 10; with a generator that always picks the first index
        // left, the two index sets are equal and every distance is 0.
        let set: Vec<Embedding> = (0..8).map(|i| emb(&[10.0 * (i % 2) as f32])).collect();
        let mut first = |_n: usize| 0;
        assert_eq!(diversity(&set, 4, &mut first).expect("div"), 0.0);
        // The second set's first draw picks 1: indices 0,1,2,3 against 1,0,2,3, two pairs of
        // different parity (10 apart) and two equal: 5 on average.
        let mut calls = 0;
        let mut shifted = |_n: usize| {
            calls += 1;
            usize::from(calls == 5)
        };
        assert_eq!(diversity(&set, 4, &mut shifted).expect("div"), 5.0);
        assert!(diversity(&set, 8, &mut first).is_err(), "needs more than 8");
        let groups = vec![set[..6].to_vec(), set[2..8].to_vec()];
        let mut calls = 0;
        let mut shifted = |_n: usize| {
            calls += 1;
            usize::from(calls == 4)
        };
        // 0,1,2 against 1,0,2 in each group: 10 + 10 + 0, twice, over 6 pairs.
        let mm = multimodality(&groups, 3, &mut shifted).expect("mm");
        assert!((mm - 40.0 / 6.0).abs() < 1e-12, "{mm}");
    }

    #[test]
    fn intervals_use_the_population_std() {
        let i = Interval::of(&[1.0, 3.0]);
        assert_eq!(i.mean, 2.0);
        assert!((i.conf - 1.96 * 1.0 / 2f64.sqrt()).abs() < 1e-12);
    }
}
