//! The tokenizer (STORM; DESIGN.md §5): a conv encoder (kernel 4, stride 2, padding 1, SiLU)
//! from a 64 × 64 or 128 × 128 RGB BEV down to 4 × 4, a linear map to 32 × 32 categorical
//! logits, and the mirrored transposed-conv decoder from a (posterior) sample back to pixels.
//! Images are (batch, 3, H, W) in [0, 1]; the reconstruction loss is the squared error summed
//! over pixels and channels, averaged over the batch.

use candle_core::{Result, Tensor};
use serde::{Deserialize, Serialize};

use crate::kernels::conv::quantized::QuantizedConvTranspose;
use crate::kernels::conv::{self, Post};
use crate::nn::{silu_with, Init, Kernels, Linear, Params};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TokenizerConfig {
    /// BEV side (64 or 128).
    pub image: usize,
    /// Channels of the first conv layer; each further layer doubles them.
    pub channels: usize,
    /// Categorical groups × classes of the latent (32 × 32).
    pub groups: usize,
    pub classes: usize,
}

impl TokenizerConfig {
    /// Number of stride-2 layers from `image` down to 4.
    pub fn layers(&self) -> usize {
        (self.image / 4).trailing_zeros() as usize
    }

    pub fn latent(&self) -> usize {
        self.groups * self.classes
    }
}

/// A conv or transposed-conv layer with kernel 4, stride 2, padding 1, computed with the
/// kernels of its parameter store.
pub struct ConvLayer {
    weight: Tensor,
    bias: Tensor,
    transposed: bool,
    backend: Kernels,
}

impl ConvLayer {
    pub fn new(p: &Params, (inputs, outputs): (usize, usize), transposed: bool) -> Result<Self> {
        let fan_in = inputs * 16;
        let shape = if transposed {
            [inputs, outputs, 4, 4]
        } else {
            [outputs, inputs, 4, 4]
        };
        Ok(Self {
            weight: p.get(&shape, "weight", Init::FanIn(fan_in))?,
            bias: p.get(&[outputs], "bias", Init::FanIn(fan_in))?,
            transposed,
            backend: p.kernels(),
        })
    }

    /// Forward FLOPs of a (batch, inputs, side, side) input: 2·k²·C_in·C_out per pixel of the
    /// smaller side.
    pub fn forward_flops(&self, batch: usize, side: usize) -> f64 {
        let d = self.weight.dims();
        let small = if self.transposed { side } else { side / 2 };
        2.0 * 16.0 * (d[0] * d[1] * small * small * batch) as f64
    }

    /// The layer, then `post`.
    pub fn forward(&self, x: &Tensor, post: Post) -> Result<Tensor> {
        let (w, b) = (&self.weight, &self.bias);
        match (self.backend, self.transposed) {
            (Kernels::Fast, false) => conv::conv2d_post(x, w, b, 2, 1, post),
            (Kernels::Fast, true) => conv::conv_transpose2d_post(x, w, b, 2, 1, post),
            (Kernels::Candle, transposed) => {
                let y = if transposed {
                    x.conv_transpose2d(w, 1, 0, 2, 1)?
                } else {
                    x.conv2d(w, 1, 2, 1, 1)?
                };
                let y = y.broadcast_add(&b.reshape((1, b.dim(0)?, 1, 1))?)?;
                match post {
                    Post::Silu => y.silu(),
                    Post::Linear => Ok(y),
                }
            }
        }
    }
}

pub struct Tokenizer {
    pub config: TokenizerConfig,
    encoder: Vec<ConvLayer>,
    to_logits: Linear,
    from_latent: Linear,
    decoder: Vec<ConvLayer>,
    kernels: Kernels,
}

impl Tokenizer {
    pub fn new(p: &Params, config: TokenizerConfig) -> Result<Self> {
        if !matches!(config.image, 64 | 128) {
            return Err(candle_core::Error::Msg(format!(
                "tokenizer: BEV size {} (choose 64 or 128)",
                config.image
            )));
        }
        let n = config.layers();
        let widths: Vec<usize> = (0..n).map(|i| config.channels << i).collect();
        let mut encoder = Vec::new();
        let mut inputs = 3;
        for (i, &w) in widths.iter().enumerate() {
            encoder.push(ConvLayer::new(
                &p.pp(&format!("encoder.{i}")),
                (inputs, w),
                false,
            )?);
            inputs = w;
        }
        let top = widths[n - 1];
        let flat = top * 16;
        let to_logits = Linear::new(&p.pp("to_logits"), flat, config.latent(), false)?;
        let from_latent = Linear::new(&p.pp("from_latent"), config.latent(), flat, false)?;
        let mut decoder = Vec::new();
        for i in 0..n {
            let from = widths[n - 1 - i];
            let to = if i + 1 < n { widths[n - 2 - i] } else { 3 };
            decoder.push(ConvLayer::new(
                &p.pp(&format!("decoder.{i}")),
                (from, to),
                true,
            )?);
        }
        Ok(Self {
            config,
            encoder,
            to_logits,
            from_latent,
            decoder,
            kernels: p.kernels(),
        })
    }

    /// Posterior logits (batch, groups, classes) of images (batch, 3, H, W).
    pub fn encode(&self, images: &Tensor) -> Result<Tensor> {
        let (batch, _c, h, w) = images.dims4()?;
        if h != self.config.image || w != self.config.image {
            return Err(candle_core::Error::Msg(format!(
                "tokenizer: image {h}×{w}, expected {0}×{0}",
                self.config.image
            )));
        }
        let mut x = images.clone();
        for conv in &self.encoder {
            x = conv.forward(&x, Post::Silu)?;
        }
        self.to_logits.forward(&x.flatten_from(1)?)?.reshape((
            batch,
            self.config.groups,
            self.config.classes,
        ))
    }

    /// Images (batch, 3, H, W) decoded from latents (batch, groups·classes).
    pub fn decode(&self, latent: &Tensor) -> Result<Tensor> {
        self.decode_from(&self.from_latent.forward(latent)?)
    }

    /// [`Tokenizer::decode`] for sampled latents given as floats, one-hot in each group (as a
    /// straight-through sample is): the first layer adds 32 of its 1,024 weight columns per
    /// frame instead of multiplying by all of them, with `columns` = its weight transposed
    /// ([`Tokenizer::from_latent_columns`]). Latents that are not one-hot take the dense path.
    /// Inference only (no gradient reaches the first layer).
    pub fn decode_sampled(&self, latents: &[f32], columns: &[f32]) -> Result<Tensor> {
        let width = self.config.latent();
        match self
            .from_latent
            .forward_one_hot(latents, self.config.groups, columns)?
        {
            Some(pre) => self.decode_from(&pre),
            None => {
                let rows = latents.len() / width;
                self.decode(&Tensor::from_slice(
                    latents,
                    (rows, width),
                    &candle_core::Device::Cpu,
                )?)
            }
        }
    }

    /// The first decoder layer's weight transposed, for [`Tokenizer::decode_sampled`].
    pub fn from_latent_columns(&self) -> Result<Vec<f32>> {
        self.from_latent.transposed_weight()
    }

    /// The decoder after its first linear layer's product: silu, reshape, transposed convs.
    fn decode_from(&self, pre: &Tensor) -> Result<Tensor> {
        let batch = pre.dim(0)?;
        let top = self.config.channels << (self.config.layers() - 1);
        let mut x = silu_with(pre, self.kernels)?.reshape((batch, top, 4, 4))?;
        for (i, conv) in self.decoder.iter().enumerate() {
            let last = i + 1 == self.decoder.len();
            x = conv.forward(&x, if last { Post::Linear } else { Post::Silu })?;
        }
        Ok(x)
    }

    /// Σ over pixels and channels of (x̂ − x)², averaged over the batch.
    pub fn reconstruction_loss(&self, decoded: &Tensor, images: &Tensor) -> Result<Tensor> {
        self.reconstruction_per_frame(decoded, images)?.mean_all()
    }

    /// Σ over pixels and channels of (x̂ − x)², one per frame: (n).
    pub fn reconstruction_per_frame(&self, decoded: &Tensor, images: &Tensor) -> Result<Tensor> {
        (decoded - images)?.sqr()?.flatten_from(1)?.sum(1)
    }
}

/// The tokenizer's decoder for inference with integer transposed convs
/// ([`QuantizedConvTranspose`]): the same first layer and SiLU as [`Tokenizer::decode_sampled`],
/// then each transposed conv in 11-bit weights and 13-bit activations, channel-last. Its frames
/// are within about a thousandth of the float decoder's and have the same bits on every
/// platform; in wasm it takes about half the time.
pub struct QuantizedDecoder {
    from_latent: Linear,
    columns: Vec<f32>,
    layers: Vec<QuantizedConvTranspose>,
    config: TokenizerConfig,
}

impl QuantizedDecoder {
    pub fn new(tokenizer: &Tokenizer) -> Result<Self> {
        let layers = tokenizer
            .decoder
            .iter()
            .map(|conv| {
                let (inputs, outputs, _, _) = conv.weight.dims4()?;
                let weight = conv.weight.to_dtype(candle_core::DType::F32)?;
                let bias = conv.bias.to_dtype(candle_core::DType::F32)?;
                QuantizedConvTranspose::new(
                    &weight.flatten_all()?.to_vec1::<f32>()?,
                    &bias.to_vec1::<f32>()?,
                    inputs,
                    outputs,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            from_latent: tokenizer.from_latent.clone(),
            columns: tokenizer.from_latent_columns()?,
            layers,
            config: tokenizer.config.clone(),
        })
    }

    /// The frames' side in pixels.
    pub fn side(&self) -> usize {
        self.config.image
    }

    /// Frames (count, side, side, 3), channel-last, from `latents` (count × latent floats), one-hot
    /// in each group as a sample is (or dense).
    pub fn decode(&self, latents: &[f32]) -> Result<Vec<f32>> {
        let width = self.config.latent();
        if latents.is_empty() || !latents.len().is_multiple_of(width) {
            return Err(candle_core::Error::Msg(format!(
                "decoder: {} floats are not a whole number of latents of {width}",
                latents.len()
            )));
        }
        let count = latents.len() / width;
        let pre =
            match self
                .from_latent
                .forward_one_hot(latents, self.config.groups, &self.columns)?
            {
                Some(pre) => pre,
                None => self.from_latent.forward(&Tensor::from_slice(
                    latents,
                    (count, width),
                    &candle_core::Device::Cpu,
                )?)?,
            };
        let pre = crate::kernels::elementwise::silu(&pre)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        // (count, top, 4, 4) to channel-last (count, 4, 4, top).
        let top = pre.len() / count / 16;
        let mut x = vec![0f32; pre.len()];
        for (from, to) in pre.chunks(top * 16).zip(x.chunks_mut(top * 16)) {
            for (c, plane) in from.chunks(16).enumerate() {
                for (p, &v) in plane.iter().enumerate() {
                    to[p * top + c] = v;
                }
            }
        }
        let mut side = 4;
        for (i, layer) in self.layers.iter().enumerate() {
            let post = if i + 1 == self.layers.len() {
                Post::Linear
            } else {
                Post::Silu
            };
            x = layer.forward(&x, count, side, side, post)?;
            side *= 2;
        }
        Ok(x)
    }
}

/// The integer decoder's determinism fingerprint: a tokenizer of `config` with seeded
/// weights ([`Params::seeded`]) decoding `frames` one-hot latents (group g's class is
/// (7g + 3f + seed) mod classes in frame f), hashed over every output float's bits. It must come
/// out the same natively and in wasm; both check one golden value.
pub fn quantized_decode_fingerprint(
    config: TokenizerConfig,
    seed: u64,
    frames: usize,
) -> Result<String> {
    let params = Params::seeded(seed, &candle_core::Device::Cpu);
    let tokenizer = Tokenizer::new(&params.pp("tokenizer"), config.clone())?;
    let decoder = QuantizedDecoder::new(&tokenizer)?;
    let mut latents = vec![0f32; frames * config.latent()];
    for f in 0..frames {
        for g in 0..config.groups {
            let class = (7 * g + 3 * f + seed as usize) % config.classes;
            latents[(f * config.groups + g) * config.classes + class] = 1.0;
        }
    }
    let mut hash = crate::util::TrajectoryHash::new();
    for v in decoder.decode(&latents)? {
        hash.bytes(&v.to_bits().to_le_bytes());
    }
    Ok(hash.hex())
}

/// Median milliseconds of the tokenizer's uses: decoding `batch` dense latents, decoding
/// `batch` sampled (one-hot) latents as the demo does per imagined strip, the same with the
/// integer decoder ([`QuantizedDecoder`], the demo's), and an encoder + decoder training step
/// on `batch` images.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct TokenizerSpeed {
    pub decode_ms: f64,
    pub sampled_decode_ms: f64,
    pub integer_decode_ms: f64,
    pub train_step_ms: f64,
}

/// Times the tokenizer of `config` built with `kernels`, `reps` runs after one warm-up, with
/// the platform's clock `now_ms` (std's `Instant` does not exist on wasm32-unknown-unknown).
pub fn speed(
    config: TokenizerConfig,
    kernels: Kernels,
    batch: usize,
    reps: usize,
    now_ms: &dyn Fn() -> f64,
) -> Result<TokenizerSpeed> {
    let device = candle_core::Device::Cpu;
    let params = Params::seeded(0, &device);
    params.set_kernels(kernels);
    let tok = Tokenizer::new(&params, config.clone())?;
    let side = config.image;
    let pixels: Vec<f32> = (0..batch * 3 * side * side)
        .map(|i| ((i * 7919) % 256) as f32 / 255.0)
        .collect();
    let images = Tensor::from_vec(pixels, (batch, 3, side, side), &device)?;
    let latent = (tok.encode(&images)?.flatten_from(1)? * 0.1)?.detach();
    let decode_ms = crate::util::median_ms(reps, now_ms, || tok.decode(&latent).map(drop))?;
    let mut samples = vec![0f32; batch * config.latent()];
    for (i, group) in samples.chunks_mut(config.classes).enumerate() {
        group[(i * 7) % config.classes] = 1.0;
    }
    let columns = tok.from_latent_columns()?;
    let sampled_decode_ms = crate::util::median_ms(reps, now_ms, || {
        tok.decode_sampled(&samples, &columns).map(drop)
    })?;
    let integer = QuantizedDecoder::new(&tok)?;
    let integer_decode_ms =
        crate::util::median_ms(reps, now_ms, || integer.decode(&samples).map(drop))?;
    let train_step_ms = crate::util::median_ms(reps, now_ms, || {
        let z = tok.encode(&images)?.flatten_from(1)?;
        let loss = tok.reconstruction_loss(&tok.decode(&z)?, &images)?;
        loss.backward().map(drop)
    })?;
    Ok(TokenizerSpeed {
        decode_ms,
        sampled_decode_ms,
        integer_decode_ms,
        train_step_ms,
    })
}
