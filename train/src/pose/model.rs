//! The stage-1 pose U-Net: a pose frame `[B, 135, 1, 1]` goes through residual blocks of 1×1
//! convolutions (GroupNorm, SiLU) whose widths change down and up the U with skip connections;
//! every block is conditioned on the timestep embedding plus the pooled text embedding
//! (scale-shift), and every level has cross-attention from the pose features to the text
//! tokens (padding masked). The output has 2 × 135 channels: v, then the raw variance
//! interpolation of [`crate::diffusion::Schedule::model_log_variance`]. The presets add a
//! gated linear path from the noised input to the head ([`InputSkip`]), not in the paper.
//!
//! The same network runs on motions ([`PoseUNet::forward_frames`]: `F` frames of each sample as
//! rows `b·F + f`, every frame attending to its sample's text) with a hook called after every
//! 1×1 convolution and every cross-attention block ([`Site`]): stage 2's temporal layers
//! ([`crate::motion::model`]) go there. With no hook, each frame is the stage-1 model's pose.

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{
    Dropout, DropoutConfig, GroupNorm, GroupNormConfig, Initializer, Linear, LinearConfig,
};
use burn::prelude::*;
use burn::tensor::TensorData;
use burn::tensor::activation::{silu, softmax};

use crate::error::TrainError;

use crate::run::TrainConfig;

/// Sizes of the U-Net; saved as `config.json` beside the weights.
#[derive(Config, Debug, PartialEq)]
pub struct PoseUNetConfig {
    /// Channels of a pose frame.
    #[config(default = 135)]
    pub pose_dim: usize,
    /// Channel width of each level, top to bottom.
    pub widths: Vec<usize>,
    /// Residual + attention blocks per level (each way).
    #[config(default = 2)]
    pub blocks_per_level: usize,
    /// Attention heads (must divide every width).
    #[config(default = 8)]
    pub heads: usize,
    /// Width of the text encoder's token embeddings.
    #[config(default = 384)]
    pub text_dim: usize,
    /// GroupNorm groups (must divide every width). Few and large: on a 1×1 "image" a group norm
    /// divides out each group's mean and scale per sample, so small groups lose the signal.
    #[config(default = 8)]
    pub groups: usize,
    /// Dropout inside residual blocks.
    #[config(default = 0.0)]
    pub dropout: f64,
    /// Output a variance interpolation beside v (learned-range variances).
    #[config(default = true)]
    pub learn_sigma: bool,
    /// A gated linear path from the noised input to the head ([`InputSkip`]): `Some(true)` in
    /// every preset. An `Option` so that a `config.json` without it (a run from before it
    /// existed) reads as `None`, no path, and its weights still load.
    #[config(default = "None")]
    pub input_skip: Option<bool>,
}

impl PoseUNetConfig {
    /// The smallest preset: trains in minutes on a CPU.
    pub fn tiny(text_dim: usize) -> Self {
        Self::new(vec![128, 256])
            .with_blocks_per_level(1)
            .with_heads(4)
            .with_text_dim(text_dim)
            .with_input_skip(Some(true))
    }

    /// The default preset.
    pub fn base(text_dim: usize) -> Self {
        Self::new(vec![256, 512, 1024])
            .with_blocks_per_level(2)
            .with_heads(8)
            .with_text_dim(text_dim)
            .with_input_skip(Some(true))
    }

    /// The most levels a U-Net may have.
    pub(crate) const MAX_LEVELS: usize = 8;
    /// The widest level (the paper preset's is 1280).
    pub(crate) const MAX_WIDTH: usize = 8192;

    /// The peak learning rate a run of this network takes unless told, by its widest level
    /// ([`TrainConfig::default_lr_for`]).
    pub fn default_lr(&self) -> f64 {
        TrainConfig::default_lr_for(self.widths.iter().copied().max().unwrap_or(0))
    }

    /// Width of the timestep embedding.
    pub(crate) fn time_dim(&self) -> usize {
        4 * self.widths[0]
    }

    /// Output channels.
    pub(crate) fn out_dim(&self) -> usize {
        if self.learn_sigma {
            2 * self.pose_dim
        } else {
            self.pose_dim
        }
    }

    /// Multiply-accumulates of one forward pass for one pose given `tokens` text tokens: every
    /// 1×1 convolution and linear layer (weights × the vectors they apply to: one per sample, or
    /// one per token for the attention keys and values), plus the attention scores and the
    /// weighted sum over tokens. Norms, activations and biases are left out, as is usual for
    /// model FLOPs; one MAC is 2 FLOPs, and a training step costs about 3× the forward pass.
    pub fn forward_macs(&self, tokens: usize) -> u64 {
        let (per_query, per_sample) = self.forward_macs_split(tokens);
        per_query + per_sample
    }

    /// [`PoseUNetConfig::forward_macs`] in two parts: what runs once per query (per pose, or
    /// per frame of a motion: the 1×1 convolutions, the query and output projections, the
    /// scores and sums) and what runs once per sample whatever its frames (the timestep and
    /// pooled-text embeddings with each block's scale-shift projection, and the text's keys and
    /// values).
    pub(crate) fn forward_macs_split(&self, tokens: usize) -> (u64, u64) {
        let (temb, w0) = (self.time_dim() as u64, self.widths[0] as u64);
        let (l, td) = (tokens as u64, self.text_dim as u64);
        let (mut q, mut s) = (
            self.pose_dim as u64 * w0,
            w0 * temb + temb * temb + td * temb,
        );
        let mut res = |cin: u64, cout: u64| {
            q += cin * cout + cout * cout + if cin != cout { cin * cout } else { 0 };
            s += temb * 2 * cout;
        };
        let mut attn_ch = Vec::new();
        let (mut ch, mut skips) = (w0, Vec::new());
        for &w in &self.widths {
            for _ in 0..self.blocks_per_level {
                res(ch, w as u64);
                attn_ch.push(w as u64);
                ch = w as u64;
                skips.push(ch);
            }
        }
        res(ch, ch);
        res(ch, ch);
        attn_ch.push(ch);
        for &w in self.widths.iter().rev() {
            for _ in 0..self.blocks_per_level {
                let skip = skips.pop().unwrap_or(ch);
                res(ch + skip, w as u64);
                attn_ch.push(w as u64);
                ch = w as u64;
            }
        }
        q += ch * self.out_dim() as u64;
        if self.has_input_skip() {
            q += self.pose_dim as u64 * self.out_dim() as u64;
            s += temb * self.out_dim() as u64;
        }
        // q and out projections and the scores and sum per query; k and v on every token.
        for c in attn_ch {
            q += 2 * c * c + 2 * l * c;
            s += 2 * l * td * c;
        }
        (q, s)
    }

    /// Whether the network has the [`InputSkip`] path.
    pub fn has_input_skip(&self) -> bool {
        self.input_skip == Some(true)
    }

    /// Checks the sizes fit together.
    pub fn validate(&self) -> Result<(), TrainError> {
        // Bounds first (a config.json given to `--init` or `sample` is input): a zero divides,
        // an absurd width allocates before anything else could refuse it.
        if self.widths.is_empty() || self.widths.len() > Self::MAX_LEVELS {
            return Err(TrainError::config(format!(
                "widths must name 1 to {} levels (has {})",
                Self::MAX_LEVELS,
                self.widths.len()
            )));
        }
        for (name, v, max) in [
            ("heads", self.heads, 256),
            ("groups", self.groups, 1024),
            ("blocks_per_level", self.blocks_per_level, 16),
            ("text_dim", self.text_dim, 16_384),
        ] {
            if !(1..=max).contains(&v) {
                return Err(TrainError::config(format!(
                    "{name} = {v}: must be in 1..={max}"
                )));
            }
        }
        if self.pose_dim != pose::POSE_DIM {
            return Err(TrainError::config(format!(
                "pose_dim = {}: tpp's poses have {} channels",
                self.pose_dim,
                pose::POSE_DIM
            )));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(TrainError::config(format!(
                "dropout = {}: must be in [0, 1)",
                self.dropout
            )));
        }
        for &w in &self.widths {
            if !(1..=Self::MAX_WIDTH).contains(&w) {
                return Err(TrainError::config(format!(
                    "width {w}: must be in 1..={}",
                    Self::MAX_WIDTH
                )));
            }
        }
        for &w in &self.widths {
            if w % self.groups != 0 {
                return Err(TrainError::config(format!(
                    "width {w} is not a multiple of groups = {}",
                    self.groups
                )));
            }
            if w % self.heads != 0 {
                return Err(TrainError::config(format!(
                    "width {w} is not a multiple of heads = {}",
                    self.heads
                )));
            }
        }
        if self.blocks_per_level == 0 {
            return Err(TrainError::config("blocks_per_level must be at least 1"));
        }
        Ok(())
    }

    /// Builds the network on `device`.
    pub fn init(&self, device: &Device) -> Result<PoseUNet, TrainError> {
        self.validate()?;
        let temb = self.time_dim();
        let w0 = self.widths[0];
        let mut down = Vec::new();
        let mut skips = Vec::new();
        let mut ch = w0;
        for &w in &self.widths {
            for _ in 0..self.blocks_per_level {
                down.push(Level::new(self, ch, w, device));
                ch = w;
                skips.push(ch);
            }
        }
        let mid_res1 = ResBlock::new(self, ch, ch, device);
        let mid_attn = AttnBlock::new(self, ch, device);
        let mid_res2 = ResBlock::new(self, ch, ch, device);
        let mut up = Vec::new();
        for &w in self.widths.iter().rev() {
            for _ in 0..self.blocks_per_level {
                let skip = skips.pop().unwrap_or(ch);
                up.push(Level::new(self, ch + skip, w, device));
                ch = w;
            }
        }
        Ok(PoseUNet {
            time1: LinearConfig::new(w0, temb).init(device),
            time2: LinearConfig::new(temb, temb).init(device),
            text_pool: LinearConfig::new(self.text_dim, temb).init(device),
            input: Conv2dConfig::new([self.pose_dim, w0], [1, 1]).init(device),
            down,
            mid_res1,
            mid_attn,
            mid_res2,
            up,
            out: Conv2dConfig::new([ch, self.out_dim()], [1, 1])
                .with_initializer(Initializer::Zeros)
                .init(device),
            input_skip: self.has_input_skip().then(|| InputSkip {
                proj: LinearConfig::new(self.pose_dim, self.out_dim()).init(device),
                gain: LinearConfig::new(temb, self.out_dim())
                    .with_initializer(Initializer::Zeros)
                    .init(device),
            }),
            time_width: w0,
        })
    }
}

/// A 1×1 convolution of a `[B, C, 1, 1]` map, computed as the matrix product it is: burn's
/// general convolution path (and its backward) is several times slower for this shape.
fn conv1x1(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let [b, cin, _, _] = x.dims();
    let [cout, _, _, _] = conv.weight.dims();
    let w = conv.weight.val().reshape([cout, cin]).transpose();
    let y = x.reshape([b, cin]).matmul(w);
    let y = match &conv.bias {
        Some(bias) => y + bias.val().reshape([1, cout]),
        None => y,
    };
    y.reshape([b, cout, 1, 1])
}

/// Where stage 2 inserts its temporal layers: after every 1×1 convolution, and after every
/// cross-attention block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Site {
    /// After a 1×1 convolution (its output).
    Conv,
    /// After a cross-attention block (its residual output).
    Attn,
}

/// What runs at each [`Site`], in the order the network reaches them; `[B·F, C, 1, 1]` in and out.
pub(crate) type Hook<'a> = &'a mut dyn FnMut(Site, Tensor<4>) -> Tensor<4>;

/// A 1×1 convolution followed by the hook's layer.
fn conv_then(conv: &Conv2d, x: Tensor<4>, hook: Hook<'_>) -> Tensor<4> {
    hook(Site::Conv, conv1x1(conv, x))
}

/// `[B, W]` → `[B·F, W]`, each sample's row repeated for its `F` frames.
pub(crate) fn per_frame(x: Tensor<2>, frames: usize) -> Tensor<2> {
    if frames == 1 {
        return x;
    }
    let [b, w] = x.dims();
    x.unsqueeze_dim::<3>(1)
        .expand([b, frames, w])
        .reshape([b * frames, w])
}

/// Multi-head cross-attention from one query vector per sample to the text tokens, as burn's
/// `CrossAttention` (same projections, initialisation and masking) but with the key and value
/// projections applied to the tokens as one `[B·L, d]` matrix: burn's 3-D linear layers
/// back-propagate through a per-sample batched product, which cost most of a training step.
#[derive(Module, Debug)]
pub(crate) struct TextAttention {
    query: Linear,
    key: Linear,
    value: Linear,
    output: Linear,
    heads: usize,
}

impl TextAttention {
    fn new(ch: usize, text_dim: usize, heads: usize, device: &Device) -> Self {
        let d_head = ch / heads;
        let lin = |din, dout| {
            LinearConfig::new(din, dout)
                .with_initializer(Initializer::KaimingUniform {
                    gain: 1.0 / (d_head as f64).sqrt(),
                    fan_out_only: false,
                })
                .init(device)
        };
        Self {
            query: lin(ch, ch),
            key: lin(text_dim, ch),
            value: lin(text_dim, ch),
            output: lin(ch, ch),
            heads,
        }
    }

    /// The keys and values of the text tokens `[B, L, d]`, each `[B, H, L, dh]`.
    fn keys_values(&self, tokens: Tensor<3>) -> (Tensor<4>, Tensor<4>) {
        let [b, l, d] = tokens.dims();
        let ch = self.query.weight.dims()[1];
        let (h, dh) = (self.heads, ch / self.heads);
        let flat = tokens.reshape([b * l, d]);
        let heads = |t: Tensor<2>| t.reshape([b, l, h, dh]).swap_dims(1, 2);
        (
            heads(self.key.forward(flat.clone())),
            heads(self.value.forward(flat)),
        )
    }

    /// `q` `[B·F, C]` (the `F` frames of each sample) attending to the sample's precomputed
    /// keys and values; `mask` `[B, L]` (true = padding) → `[B·F, C]`. With `F` = 1 this is one
    /// query per sample, as in stage 1; with more, the frames of a sample share its text.
    fn attend(
        &self,
        q: Tensor<2>,
        (k, v): &(Tensor<4>, Tensor<4>),
        mask: Tensor<2, Bool>,
        frames: usize,
    ) -> Tensor<2> {
        let [bf, c] = q.dims();
        let b = bf / frames;
        let l = k.dims()[2];
        let (h, dh) = (self.heads, c / self.heads);
        let q = self
            .query
            .forward(q)
            .reshape([b, frames, h, dh])
            .swap_dims(1, 2); // [B, H, F, dh]
        let scores = q.matmul(k.clone().transpose()) / (dh as f64).sqrt(); // [B, H, F, L]
        let scores = scores.mask_fill(mask.reshape([b, 1, 1, l]).expand([b, h, frames, l]), -1.0e4);
        let ctx = softmax(scores, 3)
            .matmul(v.clone())
            .swap_dims(1, 2)
            .reshape([bf, c]);
        self.output.forward(ctx)
    }
}

/// The text as every attention block sees it: its keys and values (in the order the blocks
/// run) and the padding mask. Computed once per caption batch, so that sampling does not
/// project the same tokens again at every denoising step.
#[derive(Debug, Clone)]
pub struct TextContext {
    kv: Vec<(Tensor<4>, Tensor<4>)>,
    mask: Tensor<2, Bool>,
}

impl TextContext {
    /// The text of the samples `idx` (in that order).
    pub fn select(&self, idx: &Tensor<1, Int>) -> Self {
        Self {
            kv: self
                .kv
                .iter()
                .map(|(k, v)| {
                    (
                        k.clone().select(0, idx.clone()),
                        v.clone().select(0, idx.clone()),
                    )
                })
                .collect(),
            mask: self.mask.clone().select(0, idx.clone()),
        }
    }
}

/// A residual block: GN → SiLU → 1×1 conv, scale-shift by the conditioning, GN → SiLU → dropout →
/// 1×1 conv (zero-initialised), plus the (projected) input.
#[derive(Module, Debug)]
pub(crate) struct ResBlock {
    norm1: GroupNorm,
    conv1: Conv2d,
    /// Conditioning → per-channel scale and shift.
    emb: Linear,
    norm2: GroupNorm,
    dropout: Dropout,
    conv2: Conv2d,
    /// 1×1 projection of the input when the width changes.
    skip: Option<Conv2d>,
}

impl ResBlock {
    fn new(cfg: &PoseUNetConfig, cin: usize, cout: usize, device: &Device) -> Self {
        Self {
            norm1: GroupNormConfig::new(cfg.groups, cin).init(device),
            conv1: Conv2dConfig::new([cin, cout], [1, 1]).init(device),
            emb: LinearConfig::new(cfg.time_dim(), 2 * cout).init(device),
            norm2: GroupNormConfig::new(cfg.groups, cout).init(device),
            dropout: DropoutConfig::new(cfg.dropout).init(),
            conv2: Conv2dConfig::new([cout, cout], [1, 1])
                .with_initializer(Initializer::Zeros)
                .init(device),
            skip: (cin != cout).then(|| Conv2dConfig::new([cin, cout], [1, 1]).init(device)),
        }
    }

    /// `x` `[B·F, C, 1, 1]`, `emb` the conditioning of the `B` samples `[B, temb]`.
    fn forward(&self, x: Tensor<4>, emb: Tensor<2>, frames: usize, hook: Hook<'_>) -> Tensor<4> {
        let h = conv_then(&self.conv1, silu(self.norm1.forward(x.clone())), hook);
        let [bf, c, _, _] = h.dims();
        // Projected once per sample, then shared by its frames.
        let e = per_frame(self.emb.forward(silu(emb)), frames).reshape([bf, 2 * c, 1, 1]);
        let scale = e.clone().slice([0..bf, 0..c]);
        let shift = e.slice([0..bf, c..2 * c]);
        let h = self.norm2.forward(h) * (scale + 1.0) + shift;
        let h = conv_then(&self.conv2, self.dropout.forward(silu(h)), hook);
        let x = match &self.skip {
            Some(p) => conv_then(p, x, hook),
            None => x,
        };
        x + h
    }
}

/// A linear path from the noised input to the output, `g ⊙ (W x_t + b)`, its gain `g` per
/// output channel a linear function of the conditioning (timestep + pooled text), zero at
/// initialisation so that the path starts closed. Without it the network's output hardly
/// depended on its input: for unit-variance data v = √ᾱ ε − √(1−ᾱ) x₀ is uncorrelated with x_t
/// channel by channel, so nothing pulls the deep path towards the input early on, and a trained
/// tiny run's v moved 0.03 per unit of x_t where denoising needs √ᾱ/√(1−ᾱ) (4 at t = 150).
/// With it, stage 2's temporal convolution after the head can filter the input itself over
/// frames (docs/motion.md, "A fifth look"). Not in Make-An-Animation's description.
#[derive(Module, Debug)]
pub(crate) struct InputSkip {
    /// Noised pose → output channels.
    proj: Linear,
    /// Conditioning → a gain per output channel (zero-initialised).
    gain: Linear,
}

impl InputSkip {
    /// `x` `[B·F, pose_dim]`, `emb` the conditioning of the `B` samples → `[B·F, out, 1, 1]`.
    fn forward(&self, x: Tensor<2>, emb: Tensor<2>, frames: usize) -> Tensor<4> {
        let g = per_frame(self.gain.forward(silu(emb)), frames);
        let y = g * self.proj.forward(x);
        let [bf, c] = y.dims();
        y.reshape([bf, c, 1, 1])
    }
}

/// Cross-attention from the pose features (one query) to the text tokens.
#[derive(Module, Debug)]
pub(crate) struct AttnBlock {
    norm: GroupNorm,
    attn: TextAttention,
    dropout: Dropout,
}

impl AttnBlock {
    fn new(cfg: &PoseUNetConfig, ch: usize, device: &Device) -> Self {
        Self {
            norm: GroupNormConfig::new(cfg.groups, ch).init(device),
            attn: TextAttention::new(ch, cfg.text_dim, cfg.heads, device),
            dropout: DropoutConfig::new(cfg.dropout).init(),
        }
    }

    fn forward(
        &self,
        x: Tensor<4>,
        kv: &(Tensor<4>, Tensor<4>),
        mask: Tensor<2, Bool>,
        frames: usize,
        hook: Hook<'_>,
    ) -> Tensor<4> {
        let [bf, c, _, _] = x.dims();
        let q = self.norm.forward(x.clone()).reshape([bf, c]);
        let a = self.dropout.forward(self.attn.attend(q, kv, mask, frames));
        hook(Site::Attn, x + a.reshape([bf, c, 1, 1]))
    }
}

/// One step of the U: a residual block, then cross-attention.
#[derive(Module, Debug)]
pub(crate) struct Level {
    res: ResBlock,
    attn: AttnBlock,
}

impl Level {
    fn new(cfg: &PoseUNetConfig, cin: usize, cout: usize, device: &Device) -> Self {
        Self {
            res: ResBlock::new(cfg, cin, cout, device),
            attn: AttnBlock::new(cfg, cout, device),
        }
    }

    fn forward(
        &self,
        x: Tensor<4>,
        emb: Tensor<2>,
        kv: &(Tensor<4>, Tensor<4>),
        mask: Tensor<2, Bool>,
        frames: usize,
        hook: Hook<'_>,
    ) -> Tensor<4> {
        let h = self.res.forward(x, emb, frames, hook);
        self.attn.forward(h, kv, mask, frames, hook)
    }
}

/// The pose U-Net.
#[derive(Module, Debug)]
pub struct PoseUNet {
    /// Sinusoidal timestep features → hidden.
    time1: Linear,
    /// Hidden → timestep embedding.
    time2: Linear,
    /// Pooled text embedding → added to the timestep embedding.
    text_pool: Linear,
    /// Pose channels → the first width.
    input: Conv2d,
    /// The down path, level by level.
    down: Vec<Level>,
    /// Bottom of the U.
    mid_res1: ResBlock,
    /// Bottom of the U.
    mid_attn: AttnBlock,
    /// Bottom of the U.
    mid_res2: ResBlock,
    /// The up path; each level also reads the matching down level's output.
    up: Vec<Level>,
    /// Final projection (zero-initialised, so the untrained model predicts 0).
    out: Conv2d,
    /// The gated path from the input to the head (absent in older runs).
    input_skip: Option<InputSkip>,
    /// Width of the sinusoidal features.
    time_width: usize,
}

/// Sinusoidal timestep features `[B, width]`: cos then sin of t · 10000^(−i/half).
pub(crate) fn timestep_features(t: &[usize], width: usize, device: &Device) -> Tensor<2> {
    let half = width / 2;
    let mut data = vec![0f32; t.len() * width];
    for (b, &step) in t.iter().enumerate() {
        for i in 0..half {
            let freq = (-(10000f64.ln()) * i as f64 / half as f64).exp();
            let arg = step as f64 * freq;
            data[b * width + i] = arg.cos() as f32;
            data[b * width + half + i] = arg.sin() as f32;
        }
    }
    Tensor::from_data(TensorData::new(data, [t.len(), width]), device)
}

impl PoseUNet {
    /// Predicts `[B, out_dim]` from noised poses `[B, pose_dim]` at steps `t`, given the text
    /// tokens `[B, L, text_dim]`, their padding mask `[B, L]` (true = padding) and the pooled
    /// text embedding `[B, text_dim]`.
    pub fn forward(
        &self,
        x: Tensor<2>,
        t: &[usize],
        tokens: Tensor<3>,
        mask: Tensor<2, Bool>,
        pooled: Tensor<2>,
    ) -> Tensor<2> {
        let ctx = self.text_context(tokens, mask);
        self.forward_with(x, t, &ctx, pooled)
    }

    /// The text's keys and values for every attention block (see [`TextContext`]).
    pub fn text_context(&self, tokens: Tensor<3>, mask: Tensor<2, Bool>) -> TextContext {
        let blocks = self
            .down
            .iter()
            .map(|l| &l.attn)
            .chain(std::iter::once(&self.mid_attn))
            .chain(self.up.iter().map(|l| &l.attn));
        TextContext {
            kv: blocks.map(|a| a.attn.keys_values(tokens.clone())).collect(),
            mask,
        }
    }

    /// [`PoseUNet::forward`] with the text already projected. Panics if `text` was made by a
    /// network with another number of attention blocks.
    pub fn forward_with(
        &self,
        x: Tensor<2>,
        t: &[usize],
        text: &TextContext,
        pooled: Tensor<2>,
    ) -> Tensor<2> {
        self.forward_frames(x, 1, t, text, pooled, &mut |_: Site, h: Tensor<4>| h)
    }

    /// The network on `F` = `frames` frames of each of `B` samples: `x` `[B·F, pose_dim]` (row
    /// `b·F + f`), steps `t`, text and pooled text of the `B` samples; `hook` runs at every
    /// [`Site`] (stage 2's temporal layers; the identity for stage 1) → `[B·F, out_dim]`.
    pub(crate) fn forward_frames(
        &self,
        x: Tensor<2>,
        frames: usize,
        t: &[usize],
        text: &TextContext,
        pooled: Tensor<2>,
        hook: Hook<'_>,
    ) -> Tensor<2> {
        let [bf, d] = x.dims();
        let device = x.device();
        let emb = self
            .time2
            .forward(silu(self.time1.forward(timestep_features(
                t,
                self.time_width,
                &device,
            ))))
            + self.text_pool.forward(pooled);
        let mask = || text.mask.clone();
        let mut kv = text.kv.iter();
        let mut next = || kv.next().expect("one key/value pair per attention block");
        // The input skip reads x before the U-Net consumes it; added to the head below.
        let skip = self
            .input_skip
            .as_ref()
            .map(|s| s.forward(x.clone(), emb.clone(), frames));
        let mut h = conv_then(&self.input, x.reshape([bf, d, 1, 1]), hook);
        let mut skips = Vec::with_capacity(self.down.len());
        for level in &self.down {
            h = level.forward(h, emb.clone(), next(), mask(), frames, hook);
            skips.push(h.clone());
        }
        h = self.mid_res1.forward(h, emb.clone(), frames, hook);
        h = self.mid_attn.forward(h, next(), mask(), frames, hook);
        h = self.mid_res2.forward(h, emb.clone(), frames, hook);
        for level in &self.up {
            let skip = skips.pop().unwrap_or_else(|| h.clone());
            h = level.forward(
                Tensor::cat(vec![h, skip], 1),
                emb.clone(),
                next(),
                mask(),
                frames,
                hook,
            );
        }
        // No norm before the head: with a 1×1 "image", a norm would divide out each sample's
        // feature scale, which the v target depends on.
        let mut out = conv1x1(&self.out, silu(h));
        if let Some(s) = skip {
            out = out + s;
        }
        let out = hook(Site::Conv, out);
        let [_, c, _, _] = out.dims();
        out.reshape([bf, c])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::{ModuleVisitor, Param};
    use burn::optim::{AdamWConfig, GradientsParams};

    fn inputs(
        device: &Device,
        b: usize,
    ) -> (Tensor<2>, Vec<usize>, Tensor<3>, Tensor<2, Bool>, Tensor<2>) {
        let normal = burn::tensor::Distribution::Normal(0.0, 1.0);
        let x = Tensor::<2>::random([b, 135], normal, device);
        let t: Vec<usize> = (0..b).map(|i| (i * 311) % 1000).collect();
        let tokens = Tensor::<3>::random([b, 5, 32], normal, device);
        // Sample 0 has 3 real tokens, the others all 5.
        let mut pad = vec![false; b * 5];
        pad[3] = true;
        pad[4] = true;
        let mask = Tensor::<2, Bool>::from_data(TensorData::new(pad, [b, 5]), device);
        let pooled = Tensor::<2>::random([b, 32], normal, device);
        (x, t, tokens, mask, pooled)
    }

    fn small() -> PoseUNetConfig {
        PoseUNetConfig::new(vec![32, 64])
            .with_blocks_per_level(1)
            .with_heads(4)
            .with_text_dim(32)
            .with_groups(8)
    }

    #[test]
    fn output_shapes_follow_the_config() {
        let device = Device::flex();
        let (x, t, tokens, mask, pooled) = inputs(&device, 3);
        let net = small().init(&device).expect("valid");
        let out = net.forward(x.clone(), &t, tokens.clone(), mask.clone(), pooled.clone());
        assert_eq!(out.dims(), [3, 270]);
        // Zero-initialised output: the untrained model predicts exactly 0.
        assert_eq!(out.abs().max().into_scalar::<f32>(), 0.0);
        let net = small()
            .with_learn_sigma(false)
            .with_blocks_per_level(2)
            .init(&device)
            .expect("valid");
        assert_eq!(net.forward(x, &t, tokens, mask, pooled).dims(), [3, 135]);
        assert!(
            PoseUNetConfig {
                widths: vec![30],
                ..small()
            }
            .init(&device)
            .expect_err("must fail")
            .to_string()
            .contains("multiple of groups")
        );
        assert!(
            PoseUNetConfig::base(384).validate().is_ok()
                && PoseUNetConfig::tiny(384).validate().is_ok()
        );
        // A config.json from elsewhere: zeros and absurd sizes are refused by name before any
        // division or allocation.
        let t = PoseUNetConfig::tiny(384);
        for (cfg, want) in [
            (
                PoseUNetConfig {
                    groups: 0,
                    ..t.clone()
                },
                "groups = 0",
            ),
            (
                PoseUNetConfig {
                    heads: 0,
                    ..t.clone()
                },
                "heads = 0",
            ),
            (
                PoseUNetConfig {
                    widths: vec![1 << 40],
                    ..t.clone()
                },
                "width 1099511627776",
            ),
            (
                PoseUNetConfig {
                    widths: vec![128; 9],
                    ..t.clone()
                },
                "1 to 8 levels",
            ),
            (
                PoseUNetConfig {
                    text_dim: 0,
                    ..t.clone()
                },
                "text_dim = 0",
            ),
            (
                PoseUNetConfig {
                    pose_dim: 7,
                    ..t.clone()
                },
                "pose_dim = 7",
            ),
            (
                PoseUNetConfig {
                    dropout: f64::NAN,
                    ..t.clone()
                },
                "dropout = NaN",
            ),
        ] {
            let e = cfg.validate().expect_err(want).to_string();
            assert!(e.contains(want), "{e}");
        }
    }

    /// The MAC count against the network's actual weights: every weight matrix counted once
    /// per sample, the key/value projections (input width = text_dim, output a level width)
    /// once per token, plus 2·L·ch for each attention's scores and sum.
    #[test]
    fn forward_macs_match_the_weights_of_the_built_network() {
        struct Count {
            text_dim: usize,
            temb: usize,
            tokens: u64,
            macs: u64,
        }
        impl ModuleVisitor for Count {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                let dims = param.val().dims();
                let n: u64 = dims.iter().map(|&d| d as u64).product();
                let per_token = D == 2 && dims[0] == self.text_dim && dims[1] != self.temb;
                if D >= 2 {
                    self.macs += n * if per_token { self.tokens } else { 1 };
                }
            }
        }
        let device = Device::flex();
        // text_dim differs from every width and from the timestep width, so the per-token
        // weights are told apart by shape.
        for cfg in [
            small().with_text_dim(24),
            small()
                .with_text_dim(40)
                .with_blocks_per_level(2)
                .with_learn_sigma(false),
            PoseUNetConfig::new(vec![16, 32, 48])
                .with_heads(4)
                .with_groups(4)
                .with_text_dim(24),
            small().with_text_dim(24).with_input_skip(Some(true)),
        ] {
            let net = cfg.init(&device).expect("valid");
            let mut c = Count {
                text_dim: cfg.text_dim,
                temb: cfg.time_dim(),
                tokens: 7,
                macs: 0,
            };
            net.visit(&mut c);
            let attn_ch: u64 = cfg
                .widths
                .iter()
                .map(|&w| 2 * (w * cfg.blocks_per_level) as u64)
                .sum::<u64>()
                + *cfg.widths.last().expect("a level") as u64;
            assert_eq!(cfg.forward_macs(7), c.macs + 2 * 7 * attn_ch, "{cfg:?}");
        }
    }

    #[test]
    fn the_input_skip_starts_closed_and_older_configs_have_none() {
        let device = Device::flex();
        let (x, t, tokens, mask, pooled) = inputs(&device, 3);
        let cfg = small().with_input_skip(Some(true));
        let net = cfg.init(&device).expect("valid");
        // Both the head and the skip's gain start at zero: the untrained model predicts 0.
        let out = net.forward(x.clone(), &t, tokens.clone(), mask.clone(), pooled.clone());
        assert_eq!(out.abs().max().into_scalar::<f32>(), 0.0);
        // Opened, the output follows the input linearly (here the head is still zero).
        let mut open = net;
        let skip = open.input_skip.as_mut().expect("on");
        skip.gain = LinearConfig::new(cfg.time_dim(), cfg.out_dim()).init(&device);
        let a = open.forward(x.clone(), &t, tokens.clone(), mask.clone(), pooled.clone());
        let b = open.forward(
            x.clone() * 2.0,
            &t,
            tokens.clone(),
            mask.clone(),
            pooled.clone(),
        );
        let z = open.forward(x.clone() * 0.0, &t, tokens, mask, pooled);
        let lin = ((b - z.clone()) - (a.clone() - z) * 2.0)
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(
            a.abs().max().into_scalar::<f32>() > 1e-3 && lin < 1e-4,
            "not linear: {lin}"
        );
        // A config.json written before the field existed: no skip, so its weights still load.
        let mut old = serde_json::to_value(small().with_input_skip(Some(true))).expect("json");
        old.as_object_mut().expect("object").remove("input_skip");
        let old: PoseUNetConfig = serde_json::from_value(old).expect("reads");
        assert!(!old.has_input_skip() && old.init(&device).expect("valid").input_skip.is_none());
        assert!(
            PoseUNetConfig::tiny(384).has_input_skip()
                && PoseUNetConfig::base(384).has_input_skip()
        );
    }

    #[test]
    fn padding_tokens_do_not_change_the_output() {
        let device = Device::flex();
        let (x, t, tokens, mask, pooled) = inputs(&device, 2);
        let mut net = small().init(&device).expect("valid");
        // Make the output layer non-zero so the output depends on the tokens at all.
        net.out = Conv2dConfig::new([32, 270], [1, 1]).init(&device);
        let a = net.forward(x.clone(), &t, tokens.clone(), mask.clone(), pooled.clone());
        // Change only sample 0's padded tokens (positions 3 and 4).
        let bump = Tensor::<3>::from_data(
            TensorData::new(
                (0..2 * 5 * 32)
                    .map(|i| {
                        if i / 32 == 3 || i / 32 == 4 {
                            10.0f32
                        } else {
                            0.0
                        }
                    })
                    .collect::<Vec<_>>(),
                [2, 5, 32],
            ),
            &device,
        );
        let b = net.forward(
            x.clone(),
            &t,
            tokens.clone() + bump,
            mask.clone(),
            pooled.clone(),
        );
        let diff = (a.clone() - b)
            .abs()
            .slice([0..1, 0..270])
            .max()
            .into_scalar::<f32>();
        assert!(diff < 1e-5, "padding changed the output by {diff}");
        // A real token does change it.
        let bump0 = Tensor::<3>::from_data(
            TensorData::new(
                (0..2 * 5 * 32)
                    .map(|i| if i / 32 == 0 { 10.0f32 } else { 0.0 })
                    .collect::<Vec<_>>(),
                [2, 5, 32],
            ),
            &device,
        );
        let c = net.forward(x, &t, tokens + bump0, mask, pooled);
        assert!(
            (a - c)
                .abs()
                .slice([0..1, 0..270])
                .max()
                .into_scalar::<f32>()
                > 1e-4
        );
    }

    #[test]
    fn texts_of_other_lengths_stacked_give_each_row_what_it_gave_alone() {
        // Sampling runs the conditional and the null text as one batch (TextBatch::stack):
        // the shorter is padded, and must be masked away exactly.
        let device = Device::flex();
        let mut net = small().init(&device).expect("valid");
        net.out = Conv2dConfig::new([32, 270], [1, 1]).init(&device);
        let normal = burn::tensor::Distribution::Normal(0.0, 1.0);
        let batch = |n: usize, l: usize| crate::text::TextBatch {
            tokens: Tensor::<3>::random([n, l, 32], normal, &device),
            mask: Tensor::<2, Bool>::from_data(
                TensorData::new(vec![false; n * l], [n, l]),
                &device,
            ),
            pooled: Tensor::<2>::random([n, 32], normal, &device),
        };
        let (a, b) = (batch(2, 5), batch(2, 2));
        let x = Tensor::<2>::random([2, 135], normal, &device);
        let t = [30, 700];
        let alone = |tb: &crate::text::TextBatch| {
            let kv = net.text_context(tb.tokens.clone(), tb.mask.clone());
            net.forward_with(x.clone(), &t, &kv, tb.pooled.clone())
        };
        let (ya, yb) = (alone(&a), alone(&b));
        let both = a.stack(b);
        assert_eq!(both.tokens.dims(), [4, 5, 32]);
        let kv = net.text_context(both.tokens, both.mask);
        let y = net.forward_with(
            Tensor::cat(vec![x.clone(), x], 0),
            &[30, 700, 30, 700],
            &kv,
            both.pooled,
        );
        let scale = ya.clone().abs().max().into_scalar::<f32>();
        assert!(scale > 1e-3, "the output must depend on the text");
        let d1 = (y.clone().slice([0..2, 0..270]) - ya)
            .abs()
            .max()
            .into_scalar::<f32>();
        let d2 = (y.slice([2..4, 0..270]) - yb)
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(d1 < 1e-5 && d2 < 1e-5, "stacked rows differ: {d1}, {d2}");
    }

    /// Collects, for every float parameter, whether its gradient exists and is non-zero.
    struct GradCheck<'a> {
        grads: &'a GradientsParams,
        total: usize,
        missing: usize,
        zero: usize,
    }

    impl ModuleVisitor for GradCheck<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.total += 1;
            match self.grads.get::<D>(param.id) {
                None => self.missing += 1,
                Some(g) => {
                    if g.abs().max().into_scalar::<f32>() == 0.0 {
                        self.zero += 1;
                    }
                }
            }
        }
    }

    #[test]
    fn gradients_reach_every_parameter() {
        let device = Device::flex().autodiff();
        let (x, t, tokens, mask, pooled) = inputs(&device, 4);
        let net = small().init(&device).expect("valid");
        let loss = |net: &PoseUNet| {
            let target = Tensor::<2>::ones([4, 270], &device);
            (net.forward(x.clone(), &t, tokens.clone(), mask.clone(), pooled.clone()) - target)
                .powi_scalar(2)
                .mean()
        };
        // Two optimiser steps first: with zero-initialised output layers (the net's last conv
        // and each block's second conv), gradients reach one layer further each step.
        let mut opt = AdamWConfig::new().init();
        let mut net = net;
        for _ in 0..2 {
            let grads = GradientsParams::from_grads(loss(&net).backward(), &net);
            net = opt.step(1e-2, net, grads);
        }
        let grads = GradientsParams::from_grads(loss(&net).backward(), &net);
        let mut check = GradCheck {
            grads: &grads,
            total: 0,
            missing: 0,
            zero: 0,
        };
        net.visit(&mut check);
        assert!(check.total > 50, "only {} parameters", check.total);
        assert_eq!(
            (check.missing, check.zero),
            (0, 0),
            "of {} parameters",
            check.total
        );
    }
}
