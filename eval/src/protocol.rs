//! The evaluation of `final_evaluations.py` (MDM's `eval_humanml.py` protocol): per replication,
//! a loader pass of the real test motions gives the "Real motion" row's R-precision, MM-Dist
//! and Diversity, a second pass the real statistics every FID is measured against, and a pass
//! of the evaluated motions the same metrics for them; each metric is reported over the
//! replications as mean ± 1.96·σ/√n. MultiModality needs several motions per text, which only a
//! generator gives: rows without them have none.
//!
//! It reads no file (the caller loads the examples and motions) and writes none.

use dataset::rng::Rng;

use crate::embed::Embedding;
use crate::humanml3d::Example;
use crate::loader::{Crop, Item, first_len, pass};
use crate::metrics::{self, Interval};
use crate::weights::Evaluator;
use crate::words::Sentence;
use crate::{Error, FEATURES};

/// Replications (`replication_times`).
pub const DEFAULT_REPLICATIONS: usize = 20;
/// The loader's batch (MDM: "This must be 32!").
pub const DEFAULT_BATCH_SIZE: usize = 32;
/// Pairs for Diversity (`diversity_times`).
pub const DEFAULT_DIVERSITY_PAIRS: usize = 300;

/// Which paper's protocol: how long the evaluated motions are and how the real ones are taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Protocol {
    /// MDM's, MoMask's and T2M-GPT's: each example at its own length; the real motions are
    /// HumanML3D's features under the loader's random crop.
    #[default]
    Mdm,
    /// Make-An-Animation's: evaluated and real motions both of 196 feature rows, the real ones
    /// converted from SMPL motions as the samples are ([`crate::maa`]), neither cropped.
    Maa,
}

impl Protocol {
    /// How the loader cuts the real motions.
    pub(crate) fn truth_crop(self) -> Crop {
        match self {
            Protocol::Mdm => Crop::Random,
            // Both sides are already 196 rows: the paper compares them whole.
            Protocol::Maa => Crop::First,
        }
    }

    /// The frames a motion for an example of `len` feature rows is generated with (T frames
    /// give T − 1 rows).
    pub fn frames(self, len: usize) -> usize {
        match self {
            Protocol::Mdm => len + 1,
            Protocol::Maa => crate::maa::FRAMES,
        }
    }

    /// Its name and what it does, for reports.
    pub fn describe(self) -> &'static str {
        match self {
            Protocol::Mdm => "mdm (examples at their own lengths, the T2M loader's rules)",
            Protocol::Maa => {
                "maa (Make-An-Animation's: every motion 196 feature rows, the real ones converted \
                 from SMPL like the samples, no crop)"
            }
        }
    }
}

/// What an evaluation is run with; recorded in its report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Settings {
    /// The protocol (the report names it at its top level).
    #[serde(skip)]
    pub protocol: Protocol,
    /// Replications.
    pub replications: usize,
    /// The first replication's seed (replication r uses a generator seeded from `seed` and r).
    pub seed: u64,
    /// Loader batch: the R-precision is over this many texts and motions.
    pub batch_size: usize,
    /// Pairs for Diversity.
    pub diversity_pairs: usize,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            protocol: Protocol::Mdm,
            replications: DEFAULT_REPLICATIONS,
            seed: 0,
            batch_size: DEFAULT_BATCH_SIZE,
            diversity_pairs: DEFAULT_DIVERSITY_PAIRS,
        }
    }
}

/// One row of the table.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Row {
    /// What was evaluated ("Real motion", or the motions' name).
    pub name: String,
    /// R-precision top 1, 2, 3.
    pub r_precision: [Interval; 3],
    /// FID against the real motions.
    pub fid: Interval,
    /// MM-Dist (the "matching score").
    pub mm_dist: Interval,
    /// Diversity.
    pub diversity: Interval,
    /// MultiModality, where several motions per text were given.
    pub multimodality: Option<Interval>,
    /// Motions per replication (full batches only).
    pub samples: usize,
}

/// The evaluation's inputs: the loader's examples, their encoded captions, and optionally a
/// motion per example to evaluate.
#[derive(Debug)]
pub struct Inputs<'a> {
    /// The examples.
    pub examples: &'a [Example],
    /// Per example, its captions encoded (in `texts` order).
    pub sentences: &'a [Vec<Sentence>],
    /// The motions evaluated, if any besides the real ones.
    pub evaluated: Option<Evaluated<'a>>,
}

/// Motions to evaluate (`[T, 263]` features, unnormalised).
#[derive(Debug, Clone, Copy)]
pub struct Evaluated<'a> {
    /// The row's name.
    pub name: &'a str,
    /// Per example, one motion per caption (a generator's), or one for all its captions.
    pub motions: &'a [Vec<Vec<f32>>],
    /// For MultiModality: groups of motions generated from one caption each (all groups of the
    /// same size).
    pub multimodality: Option<&'a [Vec<Vec<f32>>]>,
}

impl<'a> Evaluated<'a> {
    fn motion(&self, it: &Item) -> &'a [f32] {
        let m = &self.motions[it.example];
        if m.len() == 1 { &m[0] } else { &m[it.text] }
    }
}

/// MultiModality's pairs per text (`mm_num_times`).
pub(crate) const MULTIMODALITY_PAIRS: usize = 10;

/// Encodes every example's captions; a malformed token is an error naming the text file line.
pub fn sentences(
    ev: &Evaluator,
    examples: &[Example],
    texts_dir: &std::path::Path,
) -> Result<Vec<Vec<Sentence>>, Error> {
    examples
        .iter()
        .map(|e| {
            e.texts
                .iter()
                .map(|t| {
                    ev.vocabulary.sentence(&t.tokens).map_err(|d| {
                        Error::invalid(
                            texts_dir.join(format!("{}.txt", e.id)),
                            format!("line {}: {d}", t.line + 1),
                        )
                    })
                })
                .collect()
        })
        .collect()
}

struct Matched {
    hits: [usize; 3],
    dist: f64,
    motions: Vec<Embedding>,
}

impl Inputs<'_> {
    fn clip<'b>(&self, motion: &'b [f32], it: &Item, crop: Crop) -> &'b [f32] {
        match crop {
            Crop::Random => &motion[it.start * FEATURES..(it.start + it.len) * FEATURES],
            // A generated motion's own length, whatever the caption drawn.
            Crop::First => &motion[..first_len(motion.len() / FEATURES) * FEATURES],
        }
    }

    fn matched<'m>(
        &self,
        ev: &Evaluator,
        batches: &[Vec<Item>],
        crop: Crop,
        motion: &dyn Fn(&Item) -> &'m [f32],
        tick: &mut dyn FnMut(),
    ) -> Result<Matched, Error> {
        let mut m = Matched {
            hits: [0; 3],
            dist: 0.0,
            motions: Vec::new(),
        };
        for b in batches {
            let s: Vec<&Sentence> = b
                .iter()
                .map(|it| &self.sentences[it.example][it.text])
                .collect();
            let clips: Vec<&[f32]> = b.iter().map(|it| self.clip(motion(it), it, crop)).collect();
            let (t, mo) = (ev.embed_texts(&s)?, ev.embed_motions(&clips)?);
            let (hits, dist) = metrics::match_batch(&t, &mo);
            for (total, h) in m.hits.iter_mut().zip(hits) {
                *total += h;
            }
            m.dist += dist;
            m.motions.extend(mo);
            tick();
        }
        Ok(m)
    }

    /// How many batches one replication embeds (for a progress bar).
    pub fn batches_per_replication(&self, s: &Settings) -> usize {
        let full = self.examples.len() / s.batch_size.max(1);
        full * if self.evaluated.is_some() { 3 } else { 2 }
    }
}

/// One replication's metrics of one row.
#[derive(Debug, Clone, Copy)]
struct Scores {
    fid: f64,
    mm_dist: f64,
    diversity: f64,
    r_precision: [f64; 3],
    multimodality: Option<f64>,
}

/// Per replication: the real row, then the evaluated one.
type Replication = Vec<Scores>;

fn replicate(
    ev: &Evaluator,
    inp: &Inputs,
    s: &Settings,
    mm: Option<&[Vec<Embedding>]>,
    rng: &mut Rng,
    tick: &mut dyn FnMut(),
) -> Result<Replication, Error> {
    let lens: Vec<usize> = inp.examples.iter().map(|e| e.len).collect();
    let texts: Vec<usize> = inp.examples.iter().map(|e| e.texts.len()).collect();
    let truth = |it: &Item| inp.examples[it.example].features();
    let crop = s.protocol.truth_crop();
    let batches = pass(&lens, &texts, s.batch_size, crop, rng);
    let real = inp.matched(ev, &batches, crop, &truth, tick)?;
    let mut reference = Vec::new();
    for b in pass(&lens, &texts, s.batch_size, crop, rng) {
        let clips: Vec<&[f32]> = b.iter().map(|it| inp.clip(truth(it), it, crop)).collect();
        reference.extend(ev.embed_motions(&clips)?);
        tick();
    }
    let reference = metrics::statistics(&reference)?;
    let mut sets = vec![(real, None)];
    if let Some(e) = inp.evaluated {
        let of = |it: &Item| e.motion(it);
        let batches = pass(&lens, &texts, s.batch_size, Crop::First, rng);
        sets.push((inp.matched(ev, &batches, Crop::First, &of, tick)?, mm));
    }
    let mut out = Vec::new();
    for (m, mm) in sets {
        let n = m.motions.len() as f64;
        let fid = metrics::frechet(&reference, &metrics::statistics(&m.motions)?)?;
        let mut below = |k: usize| rng.below(k);
        let div = metrics::diversity(&m.motions, s.diversity_pairs, &mut below)?;
        let multimodality = mm
            .map(|g| metrics::multimodality(g, MULTIMODALITY_PAIRS, &mut below))
            .transpose()?;
        out.push(Scores {
            fid,
            mm_dist: m.dist / n,
            diversity: div,
            r_precision: m.hits.map(|h| h as f64 / n),
            multimodality,
        });
    }
    Ok(out)
}

/// The generator of replication `r`.
fn replication_rng(seed: u64, r: usize) -> Rng {
    let mut g = Rng(seed ^ 0x7470_705f_6576_616c);
    for _ in 0..=r {
        g.next_u64();
    }
    Rng(g.next_u64())
}

/// The MultiModality groups' embeddings (each motion's first `(T // 4)·4` frames).
fn mm_embeddings(ev: &Evaluator, groups: &[Vec<Vec<f32>>]) -> Result<Vec<Vec<Embedding>>, Error> {
    groups
        .iter()
        .map(|g| {
            let clips: Vec<&[f32]> = g
                .iter()
                .map(|m| &m[..first_len(m.len() / FEATURES) * FEATURES])
                .collect();
            ev.embed_motions(&clips)
        })
        .collect()
}

/// Runs the replications; `tick` is called after each embedded batch.
pub fn evaluate(
    ev: &Evaluator,
    inp: &Inputs,
    s: &Settings,
    tick: &mut dyn FnMut(),
) -> Result<Vec<Row>, Error> {
    if inp.examples.len() < s.batch_size || s.batch_size == 0 {
        return Err(Error::Metric(format!(
            "{} examples do not fill one batch of {}",
            inp.examples.len(),
            s.batch_size
        )));
    }
    if s.replications == 0 {
        return Err(Error::Metric("no replications asked for".into()));
    }
    let mm = match inp.evaluated.and_then(|e| e.multimodality) {
        Some(g) => Some(mm_embeddings(ev, g)?),
        None => None,
    };
    let mut reps = Vec::new();
    for r in 0..s.replications {
        let mut rng = replication_rng(s.seed, r);
        reps.push(replicate(ev, inp, s, mm.as_deref(), &mut rng, tick)?);
    }
    let names = std::iter::once("Real motion").chain(inp.evaluated.map(|e| e.name));
    let samples = inp.examples.len() / s.batch_size * s.batch_size;
    Ok(names
        .enumerate()
        .map(|(k, name)| {
            let col = |f: &dyn Fn(&Scores) -> f64| {
                Interval::of(&reps.iter().map(|r| f(&r[k])).collect::<Vec<_>>())
            };
            Row {
                name: name.to_string(),
                r_precision: [0, 1, 2].map(|i| col(&|r| r.r_precision[i])),
                fid: col(&|r| r.fid),
                mm_dist: col(&|r| r.mm_dist),
                diversity: col(&|r| r.diversity),
                multimodality: reps[0][k]
                    .multimodality
                    .map(|_| col(&|r| r.multimodality.unwrap_or(f64::NAN))),
                samples,
            }
        })
        .collect())
}

/// One (motion, caption) pair's embeddings, computed without the loader's random crop.
#[derive(Debug, Clone)]
pub struct Pair {
    /// `<id>#<line>` (the caption's line in `texts/<id>.txt`).
    pub key: String,
    /// The caption's embedding.
    pub text: Embedding,
    /// The motion's (its first `(T // 4)·4` frames, at most 196).
    pub motion: Embedding,
}

/// The embeddings of every example's every caption with its motion (the evaluated one when
/// given, else the real one), in batches of `batch`.
pub fn pairs(ev: &Evaluator, inp: &Inputs, batch: usize) -> Result<Vec<Pair>, Error> {
    let mut all = Vec::new();
    for (e, ex) in inp.examples.iter().enumerate() {
        for t in 0..ex.texts.len() {
            all.push((e, t));
        }
    }
    let motion = |e: usize, t: usize| match inp.evaluated {
        Some(ev) => ev.motion(&Item {
            example: e,
            text: t,
            start: 0,
            len: 0,
        }),
        None => inp.examples[e].features(),
    };
    let mut out = Vec::with_capacity(all.len());
    for chunk in all.chunks(batch.max(1)) {
        let s: Vec<&Sentence> = chunk.iter().map(|&(e, t)| &inp.sentences[e][t]).collect();
        let clips: Vec<&[f32]> = chunk
            .iter()
            .map(|&(e, t)| {
                let m = motion(e, t);
                &m[..first_len(m.len() / FEATURES) * FEATURES]
            })
            .collect();
        let (te, mo) = (ev.embed_texts(&s)?, ev.embed_motions(&clips)?);
        for ((&(e, t), text), motion) in chunk.iter().zip(te).zip(mo) {
            let ex = &inp.examples[e];
            out.push(Pair {
                key: format!("{}#{}", ex.id, ex.texts[t].line),
                text,
                motion,
            });
        }
    }
    Ok(out)
}

fn cell(i: &Interval) -> String {
    format!("{:.3}±{:.3}", i.mean, i.conf)
}

/// The rows as a Markdown table in the layout of the papers' tables.
pub fn markdown(rows: &[Row]) -> String {
    let mut s = String::from(
        "| Method | R-Precision Top 1 ↑ | Top 2 ↑ | Top 3 ↑ | FID ↓ | MM-Dist ↓ | Diversity → | MultiModality ↑ |\n\
         |---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.name,
            cell(&r.r_precision[0]),
            cell(&r.r_precision[1]),
            cell(&r.r_precision[2]),
            cell(&r.fid),
            cell(&r.mm_dist),
            cell(&r.diversity),
            r.multimodality.as_ref().map_or("—".into(), cell),
        );
    }
    s
}
