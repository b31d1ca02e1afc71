//! `tpp inspect`: summary, `--verify`, rows, `--render` and `--plot` of a shard, a build output or
//! a merged dataset, through the `report` crate; this module decodes the image to render and
//! prints.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use detect::FilterConfig;

use crate::exit::{self, UserError};

/// `tpp inspect` arguments.
#[derive(Args, Debug)]
pub struct InspectArgs {
    /// A shard (.parquet), a `tpp build` output, a `tpp merge` dataset, a folder of .parquet
    /// files (its subfolders too), a glob ('shards/*.parquet', quoted), or motion data (a `tpp
    /// motion import` output or a motion shard).
    path: PathBuf,
    /// Check checksums, row counts, schema, metadata, finite values, rotations and unique keys;
    /// exit code 3 if anything is wrong.
    #[arg(long)]
    verify: bool,
    /// Print the first N rows.
    #[arg(long, value_name = "N")]
    rows: Option<usize>,
    /// Print the row with this key.
    #[arg(long, value_name = "KEY")]
    key: Option<String>,
    /// Draw the row with this key (image, box, keypoints, 3D stick figure) into --out.
    #[arg(long, value_name = "KEY", requires = "out")]
    render: Option<String>,
    /// The PNG file for --render.
    #[arg(long, value_name = "FILE.png")]
    out: Option<PathBuf>,
    /// Draw histograms of scores, box sizes and joint angles into this PNG file.
    #[arg(long, value_name = "FILE.png")]
    plot: Option<PathBuf>,
    /// The images folder for --render (default: the one the build recorded). The image path
    /// must lie inside it, as in `tpp build`.
    #[arg(long)]
    images: Option<PathBuf>,
    /// Largest image --render decodes, in megapixels.
    #[arg(long, default_value_t = pipeline::BuildConfig::MAX_PIXELS as f64 / 1e6)]
    max_megapixels: f64,
    /// Replace the PNG of --out or --plot if it exists (else it is refused: it may not be tpp's).
    #[arg(long)]
    overwrite: bool,
    /// JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Only errors, warnings and --verify's problems on stderr: no messages.
    #[arg(short, long)]
    quiet: bool,
}

impl InspectArgs {
    /// The pixel limit of --render (0 when the flag is not a positive number).
    pub fn max_pixels(&self) -> u64 {
        crate::build::megapixels(self.max_megapixels)
    }
}

/// Checks an output of `--render`/`--plot` before any drawing: never the inspected data (or
/// inside it), nor the images folder ([`crate::outputs::check`]).
fn check_out(args: &InspectArgs, flag: &str, out: &std::path::Path) -> Result<()> {
    let mut inputs: Vec<(&str, &std::path::Path)> = vec![("the inspected data", &args.path)];
    inputs.extend(args.images.as_deref().map(|p| ("the images folder", p)));
    crate::outputs::check(
        &[(flag, out)],
        &inputs,
        crate::outputs::Existing::from_flag(args.overwrite),
    )
}

fn write_png(path: &std::path::Path, img: &opencv::core::Mat) -> Result<()> {
    let bytes = report::draw::png(img).context("encoding the PNG")?;
    dataset::write_atomically(path, &bytes).with_context(|| format!("writing {}", path.display()))
}

/// Runs `tpp inspect`; returns the exit code (3 when `--verify` finds problems).
pub fn run(args: &InspectArgs) -> Result<u8> {
    if report::motions::is_motions(&args.path) {
        return motions(args);
    }
    let d = report::open(&args.path)?;
    if let Some(key) = &args.render {
        let out = args
            .out
            .as_ref()
            .ok_or_else(|| UserError("--render needs --out FILE.png".into()))?;
        check_out(args, "--out", out)?;
        render(&d, key, args.images.as_deref(), args.max_pixels(), out)?;
        if !args.quiet {
            eprintln!("tpp: drew `{key}` into {}", out.display());
        }
        return Ok(0);
    }
    if let Some(out) = &args.plot {
        check_out(args, "--plot", out)?;
        let n = plot(&d, out)?;
        if !args.quiet {
            eprintln!("tpp: plotted {n} rows into {}", out.display());
        }
        return Ok(0);
    }
    if args.rows.is_some() || args.key.is_some() {
        print_rows(&d, args)?;
        return Ok(0);
    }
    if args.verify {
        return verify(&d, args);
    }
    let s = report::summary(&d)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    } else {
        print_summary(&args.path, &s);
    }
    Ok(0)
}

/// `--render KEY --out F.png`.
fn render(
    d: &dataset::Dataset,
    key: &str,
    images: Option<&std::path::Path>,
    max_pixels: u64,
    out: &std::path::Path,
) -> Result<()> {
    use pipeline::decode::DecodeProblem;
    if max_pixels == 0 {
        return Err(UserError("--max-megapixels must be a positive number".into()).into());
    }
    let row = report::select(d, None, Some(key))?.remove(0);
    let dir = report::images_dir(d, images)?;
    let root = dir
        .canonicalize()
        .with_context(|| format!("images folder {}", dir.display()))
        .map_err(|e| UserError(format!("{e:#}")))?;
    // The same rules as the build: inside the folder, a regular file, within the limits.
    let image = dataset::paths::resolve(&root, &row.image, "images folder")
        .and_then(|p| dataset::paths::open_checked(&root, &p, "images folder"))
        .map_err(|p| {
            let why = p.detail();
            UserError(format!(
                "the image of `{key}` ({}) under {}: {why}",
                row.image,
                root.display()
            ))
        })
        .and_then(|f| {
            pipeline::decode::decode_reader(f, max_pixels).map_err(|e| {
                let (DecodeProblem::Undecodable(why) | DecodeProblem::TooLarge(why)) = e;
                UserError(format!(
                    "{}: cannot decode the image of `{key}`: {why}",
                    root.join(&row.image).display()
                ))
            })
        })?;
    let (img, _) =
        report::draw::render(&row, &image, FilterConfig::KEYPOINT_SCORE).context("drawing")?;
    write_png(out, &img)?;
    Ok(())
}

/// `--plot F.png`; the rows plotted.
fn plot(d: &dataset::Dataset, out: &std::path::Path) -> Result<usize> {
    let mut scores = Vec::new();
    let mut shorts = Vec::new();
    let mut dist = report::Distributions::default();
    report::for_each_row(d, |r| {
        scores.push(r.det_score);
        shorts.push((r.bbox[2] - r.bbox[0]).min(r.bbox[3] - r.bbox[1]));
        dist.add(r);
    })?;
    let data = report::draw::PlotData::new(&scores, &shorts, dist.joint_angle);
    let img = report::draw::plot(&data, scores.len() as u64).context("drawing")?;
    write_png(out, &img)?;
    Ok(scores.len())
}

/// `--rows N` / `--key K`, on stdout.
fn print_rows(d: &dataset::Dataset, args: &InspectArgs) -> Result<()> {
    for r in report::select(d, args.rows, args.key.as_deref())? {
        if args.json {
            println!("{}", report::row_json(&r));
        } else {
            println!(
                "{}\t{}\tscore {:.3}\tbox [{:.1}, {:.1}, {:.1}, {:.1}]\t{}x{}",
                r.key,
                r.image,
                r.det_score,
                r.bbox[0],
                r.bbox[1],
                r.bbox[2],
                r.bbox[3],
                r.width,
                r.height
            );
            println!("  caption: {:?}", r.caption);
            println!("  root 6D: {:?}", &r.pose[pose::ROOT]);
        }
    }
    Ok(())
}

/// Problems printed before "... and N more".
const PROBLEMS_SHOWN: usize = 50;

/// `--verify`: problems on stderr (and as JSON with `--json`); exit code 3 if any.
fn verify(d: &dataset::Dataset, args: &InspectArgs) -> Result<u8> {
    let (rows, problems) = report::verify(d)?;
    Ok(report_problems(args, rows, "rows", &problems))
}

/// `tpp inspect` on motion data: the summary, `--verify`, `--rows`/`--key`, `--render`.
fn motions(args: &InspectArgs) -> Result<u8> {
    let m = report::motions::open_motions(&args.path)?;
    if let Some(key) = &args.render {
        return render_motion(args, &m, key);
    }
    if args.verify {
        let (n, problems) = report::motions::verify_motions(&m)?;
        return Ok(report_problems(args, n, "examples", &problems));
    }
    if args.rows.is_some() || args.key.is_some() {
        return print_motions(args, &m);
    }
    let s = report::motions::motion_summary(&m)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    } else {
        print_motion_summary(&args.path, &s);
    }
    Ok(0)
}

/// `--render KEY --out FILE.png`: the example's filmstrip.
fn render_motion(args: &InspectArgs, m: &report::motions::Motions, key: &str) -> Result<u8> {
    let out = args
        .out
        .as_ref()
        .ok_or_else(|| UserError("--render needs --out FILE.png".into()))?;
    check_out(args, "--out", out)?;
    let r = report::motions::find_motion(m, key)?;
    let title = match r.captions.first() {
        Some(c) => format!("{key}: {c}"),
        None => format!("{key} (no caption)"),
    };
    let (img, _) = report::draw::filmstrip(&title, &r.pose, r.fps).context("drawing")?;
    write_png(out, &img)?;
    if !args.quiet {
        eprintln!(
            "tpp: drew `{key}` ({} frames) into {}",
            r.pose.len(),
            out.display()
        );
    }
    Ok(0)
}

/// `--rows N` / `--key KEY`: examples as text or JSON lines.
fn print_motions(args: &InspectArgs, m: &report::motions::Motions) -> Result<u8> {
    let mut shown = 0usize;
    let mut found = false;
    report::motions::for_each_motion(m, |_, _, r| {
        let wanted = match (&args.key, args.rows) {
            (Some(k), _) => *k == r.key,
            (None, Some(n)) => shown < n,
            (None, None) => false,
        };
        if !wanted {
            return;
        }
        shown += 1;
        found = true;
        if args.json {
            let j = serde_json::json!({
                "key": r.key, "split": r.split, "source": r.source,
                "start_frame": r.start_frame, "end_frame": r.end_frame, "mirrored": r.mirrored,
                "fps": r.fps, "frames": r.pose.len(), "captions": r.captions, "tokens": r.tokens,
            });
            let mut j = j;
            dataset::tidy_floats(&mut j);
            println!("{j}");
        } else {
            println!(
                "{}	{}	{} frames at {:.1} fps	{}{}",
                r.key,
                if r.split.is_empty() { "-" } else { &r.split },
                r.pose.len(),
                r.fps,
                r.source,
                if r.mirrored { " (mirrored)" } else { "" }
            );
            for c in &r.captions {
                println!("  caption: {c}");
            }
        }
    })?;
    if let (Some(k), false) = (&args.key, found) {
        return Err(UserError(format!("no example with key `{k}`")).into());
    }
    Ok(0)
}

fn print_motion_summary(path: &std::path::Path, s: &report::motions::MotionSummary) {
    println!("{} ({})", path.display(), s.kind);
    println!(
        "  examples {}  frames {}  hours {:.2}  shards {}",
        s.examples, s.frames, s.hours, s.shards
    );
    println!(
        "  mirrored {} ({:.1} %)  without captions {}",
        s.mirrored,
        100.0 * s.mirrored_share,
        s.unconditional
    );
    let list = |m: &std::collections::BTreeMap<String, u64>| {
        m.iter()
            .map(|(k, n)| format!("{k} {n}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    println!("  by split: {}", list(&s.by_split));
    println!("  by source: {}", list(&s.by_source));
    let f = s.frames_per_example;
    if let (Some(min), Some(p50), Some(max)) = (f.min, f.p50, f.max) {
        println!("  frames per example  min {min}  p50 {p50}  max {max}");
    }
    if let Some(c) = &s.counts {
        println!(
            "  index rows {}  imported {}  rejected {}",
            c.index_rows, c.rows_imported, c.rows_rejected
        );
        for (k, v) in &c.rejected_by_reason {
            println!("    {k:<18} {v}");
        }
    }
}

/// Prints `--verify`'s problems and returns the exit code (3 if any).
fn report_problems(args: &InspectArgs, rows: u64, what: &str, problems: &[report::Problem]) -> u8 {
    if args.json {
        println!(
            "{}",
            serde_json::json!({"rows": rows, "ok": problems.is_empty(), "problems": problems})
        );
    }
    for p in problems.iter().take(PROBLEMS_SHOWN) {
        eprintln!("tpp: {p}");
    }
    if problems.len() > PROBLEMS_SHOWN {
        eprintln!(
            "tpp: ... and {} more problems",
            problems.len() - PROBLEMS_SHOWN
        );
    }
    if problems.is_empty() {
        if !args.quiet {
            eprintln!(
                "tpp: {} verified: {rows} {what}, no problems",
                args.path.display()
            );
        }
        return 0;
    }
    eprintln!(
        "tpp: {} FAILED verification: {} problem(s)",
        args.path.display(),
        problems.len()
    );
    exit::VERIFY_FAILED
}

fn print_summary(path: &std::path::Path, s: &report::Summary) {
    println!("{} ({})", path.display(), s.kind);
    if s.demo_models {
        println!(
            "  WARNING: built with the synthetic demo models (they detect red regions, not people): not a real dataset"
        );
    }
    println!("  rows {}  shards {}  bytes {}", s.rows, s.shards, s.bytes);
    if let Some(c) = &s.counts {
        println!(
            "  CSV rows {}  accepted {}  rejected {}  acceptance {:.1} %",
            c.rows_read,
            c.accepted,
            c.rejected,
            100.0 * s.acceptance_rate.unwrap_or(0.0)
        );
        for (k, v) in &c.rejected_by_reason {
            println!("    {k:<18} {v}");
        }
    }
    for (d, label) in [
        (&s.det_score, "det score"),
        (&s.box_short_side, "box short side"),
        (&s.box_long_side, "box long side"),
    ] {
        if d.n > 0 {
            let v = |x: Option<f32>| x.unwrap_or(0.0);
            println!(
                "  {label:<15} min {:.3}  p05 {:.3}  p50 {:.3}  p95 {:.3}  max {:.3}",
                v(d.min),
                v(d.p05),
                v(d.p50),
                v(d.p95),
                v(d.max)
            );
        }
    }
    let columns: Vec<String> = s
        .schema
        .iter()
        .map(|c| format!("{} {}", c.name, c.data_type))
        .collect();
    println!("  schema: {}", columns.join(", "));
    for m in ["detector", "lifter"] {
        let v = &s.models[m];
        if v.is_object() {
            println!(
                "  {m}: {} (sha256 {})",
                v["model_path"].as_str().unwrap_or("?"),
                v["sha256"].as_str().unwrap_or("?")
            );
        }
    }
    if let Some(filter) = s.config["filter"].as_object() {
        let mut f = s.config["filter"].clone();
        dataset::tidy_floats(&mut f);
        let items: Vec<String> = filter.keys().map(|k| format!("{k} {}", f[k])).collect();
        println!("  filter: {}", items.join(", "));
    }
}
