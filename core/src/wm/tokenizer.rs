//! The tokenizer (STORM; DESIGN.md §5): a conv encoder (kernel 4, stride 2, padding 1, SiLU)
//! from a 64 × 64 or 128 × 128 RGB BEV down to 4 × 4, a linear map to 32 × 32 categorical
//! logits, and the mirrored transposed-conv decoder from a (posterior) sample back to pixels.
//! Images are (batch, 3, H, W) in [0, 1]; the reconstruction loss is the squared error summed
//! over pixels and channels, averaged over the batch.

use candle_core::{Result, Tensor};
use serde::{Deserialize, Serialize};

use crate::conv;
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
    /// Which kernels run the convolutions and SiLUs (same numbers; `candle` is the reference).
    #[serde(default)]
    pub kernels: Kernels,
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

/// A conv or transposed-conv layer with kernel 4, stride 2, padding 1.
struct Conv {
    weight: Tensor,
    bias: Tensor,
    transposed: bool,
    backend: Kernels,
}

impl Conv {
    fn new(
        p: &Params,
        (inputs, outputs): (usize, usize),
        transposed: bool,
        backend: Kernels,
    ) -> Result<Self> {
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
            backend,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (w, b) = (&self.weight, &self.bias);
        match (self.backend, self.transposed) {
            (Kernels::Fast, false) => return conv::conv2d(x, w, b, 2, 1),
            (Kernels::Fast, true) => return conv::conv_transpose2d(x, w, b, 2, 1),
            (Kernels::Candle, _) => {}
        }
        let y = if self.transposed {
            x.conv_transpose2d(&self.weight, 1, 0, 2, 1)?
        } else {
            x.conv2d(&self.weight, 1, 2, 1, 1)?
        };
        let channels = self.bias.dim(0)?;
        y.broadcast_add(&self.bias.reshape((1, channels, 1, 1))?)
    }
}

pub struct Tokenizer {
    pub config: TokenizerConfig,
    encoder: Vec<Conv>,
    to_logits: Linear,
    from_latent: Linear,
    decoder: Vec<Conv>,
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
            encoder.push(Conv::new(
                &p.pp(&format!("encoder.{i}")),
                (inputs, w),
                false,
                config.kernels,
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
            decoder.push(Conv::new(
                &p.pp(&format!("decoder.{i}")),
                (from, to),
                true,
                config.kernels,
            )?);
        }
        Ok(Self {
            config,
            encoder,
            to_logits,
            from_latent,
            decoder,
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
            x = silu_with(&conv.forward(&x)?, self.config.kernels)?;
        }
        self.to_logits.forward(&x.flatten_from(1)?)?.reshape((
            batch,
            self.config.groups,
            self.config.classes,
        ))
    }

    /// Images (batch, 3, H, W) decoded from latents (batch, groups·classes).
    pub fn decode(&self, latent: &Tensor) -> Result<Tensor> {
        let batch = latent.dim(0)?;
        let top = self.config.channels << (self.config.layers() - 1);
        let mut x = silu_with(&self.from_latent.forward(latent)?, self.config.kernels)?
            .reshape((batch, top, 4, 4))?;
        for (i, conv) in self.decoder.iter().enumerate() {
            x = conv.forward(&x)?;
            if i + 1 < self.decoder.len() {
                x = silu_with(&x, self.config.kernels)?;
            }
        }
        Ok(x)
    }

    /// Σ over pixels and channels of (x̂ − x)², averaged over the batch.
    pub fn reconstruction_loss(&self, decoded: &Tensor, images: &Tensor) -> Result<Tensor> {
        let batch = images.dim(0)?;
        (decoded - images)?.sqr()?.sum_all()? / batch as f64
    }
}
