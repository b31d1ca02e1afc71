//! The stage-1 pose U-Net: a pose frame `[B, 135, 1, 1]` goes through residual blocks of 1×1
//! convolutions (GroupNorm, SiLU) whose widths change down and up the U with skip connections;
//! every block is conditioned on the timestep embedding plus the pooled text embedding
//! (scale-shift), and every level has cross-attention from the pose features to the text
//! tokens (padding masked). The output has 2 × 135 channels: v, then the raw variance
//! interpolation of [`crate::diffusion::Schedule::model_log_variance`].

use burn::nn::attention::{CrossAttention, CrossAttentionConfig};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{
    Dropout, DropoutConfig, GroupNorm, GroupNormConfig, Initializer, Linear, LinearConfig,
};
use burn::prelude::*;
use burn::tensor::TensorData;
use burn::tensor::activation::silu;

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
}

impl PoseUNetConfig {
    /// The smallest preset: trains in minutes on a CPU.
    pub fn tiny(text_dim: usize) -> Self {
        Self::new(vec![128, 256])
            .with_blocks_per_level(1)
            .with_heads(4)
            .with_text_dim(text_dim)
    }

    /// The default preset.
    pub fn base(text_dim: usize) -> Self {
        Self::new(vec![256, 512, 1024])
            .with_blocks_per_level(2)
            .with_heads(8)
            .with_text_dim(text_dim)
    }

    /// Width of the timestep embedding.
    pub fn time_dim(&self) -> usize {
        4 * self.widths[0]
    }

    /// Output channels.
    pub fn out_dim(&self) -> usize {
        if self.learn_sigma {
            2 * self.pose_dim
        } else {
            self.pose_dim
        }
    }

    /// Checks the sizes fit together.
    pub fn validate(&self) -> Result<(), String> {
        if self.widths.is_empty() {
            return Err("widths must name at least one level".into());
        }
        for &w in &self.widths {
            if w % self.groups != 0 {
                return Err(format!(
                    "width {w} is not a multiple of groups = {}",
                    self.groups
                ));
            }
            if w % self.heads != 0 {
                return Err(format!(
                    "width {w} is not a multiple of heads = {}",
                    self.heads
                ));
            }
        }
        if self.blocks_per_level == 0 {
            return Err("blocks_per_level must be at least 1".into());
        }
        Ok(())
    }

    /// Builds the network on `device`.
    pub fn init(&self, device: &Device) -> Result<PoseUNet, String> {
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
            time_width: w0,
        })
    }
}

/// A residual block: GN → SiLU → 1×1 conv, scale-shift by the conditioning, GN → SiLU → dropout →
/// 1×1 conv (zero-initialised), plus the (projected) input.
#[derive(Module, Debug)]
pub struct ResBlock {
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

    fn forward(&self, x: Tensor<4>, emb: Tensor<2>) -> Tensor<4> {
        let h = self.conv1.forward(silu(self.norm1.forward(x.clone())));
        let [b, c, _, _] = h.dims();
        let e = self.emb.forward(silu(emb)).reshape([b, 2 * c, 1, 1]);
        let scale = e.clone().slice([0..b, 0..c]);
        let shift = e.slice([0..b, c..2 * c]);
        let h = self.norm2.forward(h) * (scale + 1.0) + shift;
        let h = self.conv2.forward(self.dropout.forward(silu(h)));
        let x = match &self.skip {
            Some(p) => p.forward(x),
            None => x,
        };
        x + h
    }
}

/// Cross-attention from the pose features (one query) to the text tokens.
#[derive(Module, Debug)]
pub struct AttnBlock {
    norm: GroupNorm,
    attn: CrossAttention,
}

impl AttnBlock {
    fn new(cfg: &PoseUNetConfig, ch: usize, device: &Device) -> Self {
        Self {
            norm: GroupNormConfig::new(cfg.groups, ch).init(device),
            attn: CrossAttentionConfig::new(ch, cfg.text_dim, cfg.heads, cfg.heads, ch / cfg.heads)
                .with_dropout(cfg.dropout)
                .init(device),
        }
    }

    /// `mask` is true where a token is padding.
    fn forward(&self, x: Tensor<4>, tokens: Tensor<3>, mask: Tensor<2, Bool>) -> Tensor<4> {
        let [b, c, _, _] = x.dims();
        let q = self.norm.forward(x.clone()).reshape([b, 1, c]);
        let a = self.attn.forward(q, tokens, Some(mask));
        x + a.reshape([b, c, 1, 1])
    }
}

/// One step of the U: a residual block, then cross-attention.
#[derive(Module, Debug)]
pub struct Level {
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
        tokens: Tensor<3>,
        mask: Tensor<2, Bool>,
    ) -> Tensor<4> {
        self.attn.forward(self.res.forward(x, emb), tokens, mask)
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
    /// Width of the sinusoidal features.
    time_width: usize,
}

/// Sinusoidal timestep features `[B, width]`: cos then sin of t · 10000^(−i/half).
pub fn timestep_features(t: &[usize], width: usize, device: &Device) -> Tensor<2> {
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
        let [b, d] = x.dims();
        let device = x.device();
        let emb = self
            .time2
            .forward(silu(self.time1.forward(timestep_features(
                t,
                self.time_width,
                &device,
            ))))
            + self.text_pool.forward(pooled);
        let mut h = self.input.forward(x.reshape([b, d, 1, 1]));
        let mut skips = Vec::with_capacity(self.down.len());
        for level in &self.down {
            h = level.forward(h, emb.clone(), tokens.clone(), mask.clone());
            skips.push(h.clone());
        }
        h = self.mid_res1.forward(h, emb.clone());
        h = self.mid_attn.forward(h, tokens.clone(), mask.clone());
        h = self.mid_res2.forward(h, emb.clone());
        for level in &self.up {
            let skip = skips.pop().unwrap_or_else(|| h.clone());
            h = level.forward(
                Tensor::cat(vec![h, skip], 1),
                emb.clone(),
                tokens.clone(),
                mask.clone(),
            );
        }
        // No norm before the head: with a 1×1 "image", a norm would divide out each sample's
        // feature scale, which the v target depends on.
        let out = self.out.forward(silu(h));
        let [_, c, _, _] = out.dims();
        out.reshape([b, c])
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
            .contains("multiple of groups")
        );
        assert!(
            PoseUNetConfig::base(384).validate().is_ok()
                && PoseUNetConfig::tiny(384).validate().is_ok()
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
