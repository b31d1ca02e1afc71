//! `loss.png` of a run, from its `metrics.jsonl`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use opencv::core::Mat;
use train::run::StepLog;
use train::validation::Validation;

/// Draws `RUN/loss.png` from `RUN/metrics.jsonl`: the training loss, v MSE and bound term
/// and the validation EMA's v MSE per timestep bucket against the step (log scale); below,
/// when the run validated with retrieval, R@1 and R@3 (0–1) and the median angle of samples
/// to their caption's own pose. Lines a kill cut short are left out. Returns the picture's
/// path, or `None` when there is nothing to plot yet.
pub fn plot_losses(run: &Path) -> Result<Option<PathBuf>> {
    let metrics = run.join(train::run::files::METRICS);
    let bytes = dataset::read_own(&metrics, train::run::files::MAX_METRICS_BYTES)
        .with_context(|| format!("reading {}", metrics.display()))?;
    let text = String::from_utf8_lossy(&bytes);
    let logs: Vec<StepLog> = text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let validated: Vec<(f64, &Validation)> = logs
        .iter()
        .filter_map(|l| l.validation.as_ref().map(|v| (l.step as f64, v)))
        .collect();
    let names = bucket_names(&validated);
    let curves = loss_curves(&logs, &validated, &names);
    let title = format!("{} ({} log lines)", run.display(), logs.len());
    let Some((img, _)) =
        report::draw::loss_curve(&title, &curves).context("drawing the loss curve")?
    else {
        return Ok(None);
    };
    let mut panels = vec![img];
    retrieval_panels(&validated, &mut panels)?;
    let img = report::draw::stack(&panels).context("stacking the loss picture")?;
    let out = run.join(train::run::files::LOSS_PNG);
    let bytes = report::draw::png(&img).context("encoding the loss curve")?;
    dataset::write_atomically(&out, &bytes)
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(Some(out))
}

/// The validation buckets' curve names (`val t0-49`, ...), from the first validation.
fn bucket_names(validated: &[(f64, &Validation)]) -> Vec<String> {
    validated
        .first()
        .map(|(_, v)| {
            v.buckets
                .iter()
                .map(|b| format!("val t{}-{}", b.t_from, b.t_to - 1))
                .collect()
        })
        .unwrap_or_default()
}

/// The training loss, v MSE and bound term, then one validation curve per bucket (the EMA's
/// v MSE), light to dark with the noise level.
fn loss_curves<'a>(
    logs: &[StepLog],
    validated: &[(f64, &Validation)],
    names: &'a [String],
) -> Vec<report::draw::Curve<'a>> {
    let series = |f: fn(&StepLog) -> f64| -> Vec<(f64, f64)> {
        logs.iter().map(|l| (l.step as f64, f(l))).collect()
    };
    let mut curves: Vec<report::draw::Curve> = vec![
        ("loss", (140, 60, 0), series(|l| l.loss)),
        ("v mse", (0, 140, 255), series(|l| l.mse)),
        ("vb term", (0, 160, 0), series(|l| l.vb)),
    ];
    const SHADES: [(u8, u8, u8); 4] = [
        (200, 160, 255),
        (150, 90, 230),
        (100, 40, 180),
        (60, 0, 110),
    ];
    for (k, name) in names.iter().enumerate() {
        let points = validated
            .iter()
            .filter_map(|(s, v)| v.buckets.get(k).map(|b| (*s, b.ema.mse)))
            .collect();
        curves.push((name.as_str(), SHADES[k % SHADES.len()], points));
    }
    curves
}

/// The retrieval panels (R@1 and R@3; the median angle to the caption's own pose), when the
/// run validated with retrieval.
fn retrieval_panels(validated: &[(f64, &Validation)], panels: &mut Vec<Mat>) -> Result<()> {
    let retrieval: Vec<(f64, &train::validation::Retrieval)> = validated
        .iter()
        .filter_map(|(s, v)| v.retrieval.as_ref().map(|r| (*s, r)))
        .collect();
    if !retrieval.is_empty() {
        let pick = |f: fn(&train::validation::Retrieval) -> f64| -> Vec<(f64, f64)> {
            retrieval.iter().map(|(s, r)| (*s, f(r))).collect()
        };
        let rates = [
            ("R@1", (0, 0, 200), pick(|r| r.r1)),
            ("R@3", (0, 140, 255), pick(|r| r.r3)),
        ];
        let title = format!(
            "validation retrieval: own pose among {} (chance R@1 {:.3})",
            retrieval[0].1.gallery,
            1.0 / retrieval[0].1.gallery.max(1) as f64
        );
        let angle = [(
            "median angle to own, deg",
            (60, 60, 60),
            pick(|r| r.median_angle_deg),
        )];
        for (t, c, range) in [
            (title.as_str(), &rates[..], Some((0.0, 1.0))),
            (
                "validation: median angle of samples to their caption's own pose (degrees)",
                &angle[..],
                Some((0.0, 10.0)),
            ),
        ] {
            if let Some((p, _)) =
                report::draw::value_curve(t, c, range).context("drawing the retrieval curve")?
            {
                panels.push(p);
            }
        }
    }
    Ok(())
}
