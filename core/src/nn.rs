//! Building blocks that train on candle's CPU backend: a seeded parameter store (the CPU
//! device cannot be seeded, so every initial weight is drawn from our own ChaCha stream), a
//! linear layer, a tanh/SiLU MLP, a GRU cell, and `atan` / `sigmoid` composed from ops that
//! carry gradients (candle has no `atan`, and composing keeps every gradient path explicit).

use std::cell::RefCell;
use std::collections::{BTreeMap, HashMap};
use std::rc::Rc;

use candle_core::{DType, Device, Result, Tensor, Var};

pub use crate::kernels::elementwise::{gru_cell, sigmoid, silu, tanh};
use crate::kernels::linear;
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// How a new weight is initialised.
#[derive(Clone, Debug)]
pub enum Init {
    /// Uniform in ±1/√fan_in (PyTorch's default for linear layers).
    FanIn(usize),
    Zeros,
    Const(f32),
    /// Exactly these values, in row-major order.
    Values(Vec<f32>),
}

struct Store {
    vars: BTreeMap<String, Var>,
    source: Option<HashMap<String, Tensor>>,
    rng: ChaCha8Rng,
    kernels: Kernels,
}

/// Creates (seeded) or loads (from a safetensors map) named parameters. Names follow the
/// module tree: `encoder.gru.w_in`, `predictor.residual.l0.weight`, ...
#[derive(Clone)]
pub struct Params {
    store: Rc<RefCell<Store>>,
    prefix: String,
    device: Device,
}

impl Params {
    /// Fresh parameters drawn from `seed`.
    pub fn seeded(seed: u64, device: &Device) -> Self {
        Self::with_source(None, seed, device)
    }

    /// Parameters loaded from `tensors`; a missing name or a wrong shape is an error that names it.
    pub fn loaded(tensors: HashMap<String, Tensor>, device: &Device) -> Self {
        Self::with_source(Some(tensors), 0, device)
    }

    fn with_source(source: Option<HashMap<String, Tensor>>, seed: u64, device: &Device) -> Self {
        Self {
            store: Rc::new(RefCell::new(Store {
                vars: BTreeMap::new(),
                source,
                rng: ChaCha8Rng::seed_from_u64(seed),
                kernels: Kernels::default(),
            })),
            prefix: String::new(),
            device: device.clone(),
        }
    }

    /// A view whose names are prefixed with `name.`.
    pub fn pp(&self, name: &str) -> Self {
        let prefix = if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        };
        Self {
            store: Rc::clone(&self.store),
            prefix,
            device: self.device.clone(),
        }
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The kernels that modules built from this store (and its `pp` views) compute with.
    pub fn kernels(&self) -> Kernels {
        self.store.borrow().kernels
    }

    /// Chooses the kernels of the modules built after this call (a speed setting: the numbers
    /// are the same).
    pub fn set_kernels(&self, kernels: Kernels) {
        self.store.borrow_mut().kernels = kernels;
    }

    /// The parameter `name` of `shape`.
    pub fn get(&self, shape: &[usize], name: &str, init: Init) -> Result<Tensor> {
        let full = if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        };
        let mut store = self.store.borrow_mut();
        if let Some(v) = store.vars.get(&full) {
            return Ok(v.as_tensor().clone());
        }
        let tensor = match &store.source {
            Some(source) => {
                let t = weight_named(source, &full)?;
                if t.dims() != shape {
                    return Err(candle_core::Error::Msg(format!(
                        "weights: tensor `{full}` has shape {:?}, the model needs {shape:?}",
                        t.dims()
                    )));
                }
                t.to_dtype(DType::F32)?.to_device(&self.device)?
            }
            None => {
                let n: usize = shape.iter().product();
                let data: Vec<f32> = match init {
                    Init::Zeros => vec![0.0; n],
                    Init::Const(c) => vec![c; n],
                    Init::Values(v) if v.len() == n => v,
                    Init::Values(v) => {
                        return Err(candle_core::Error::Msg(format!(
                            "`{full}`: {} initial values for {n} entries",
                            v.len()
                        )))
                    }
                    Init::FanIn(fan_in) => {
                        let bound = 1.0 / (fan_in.max(1) as f32).sqrt();
                        (0..n)
                            .map(|_| store.rng.random_range(-bound..bound))
                            .collect()
                    }
                };
                Tensor::from_vec(data, shape, &self.device)?
            }
        };
        let var = Var::from_tensor(&tensor)?;
        let out = var.as_tensor().clone();
        store.vars.insert(full, var);
        Ok(out)
    }

    /// Every parameter as safetensors bytes, together with `extra` tensors (normalisation and
    /// the like) that are not trained.
    pub fn to_safetensors(&self, extra: Vec<(String, Tensor)>) -> Result<Vec<u8>> {
        let mut tensors: Vec<(String, Tensor)> = self
            .vars()
            .into_iter()
            .map(|(k, v)| (k, v.as_tensor().clone()))
            .collect();
        tensors.extend(extra);
        let views: Vec<(&str, &Tensor)> = tensors.iter().map(|(k, t)| (k.as_str(), t)).collect();
        safetensors::serialize(views, None)
            .map_err(|e| candle_core::Error::Msg(format!("weights: {e}")))
    }

    /// Every parameter created so far, by name.
    pub fn vars(&self) -> BTreeMap<String, Var> {
        self.store.borrow().vars.clone()
    }
}

/// The tensor `name` of a loaded weight file, or an error naming it.
pub fn weight_named<'a>(tensors: &'a HashMap<String, Tensor>, name: &str) -> Result<&'a Tensor> {
    tensors
        .get(name)
        .ok_or_else(|| candle_core::Error::Msg(format!("weights: missing tensor `{name}`")))
}

/// y = x Wᵀ + b for x of shape (..., in).
#[derive(Clone, Debug)]
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
    kernels: Kernels,
}

impl Linear {
    pub fn new(p: &Params, inputs: usize, outputs: usize, zero: bool) -> Result<Self> {
        let init = if zero {
            Init::Zeros
        } else {
            Init::FanIn(inputs)
        };
        Self::custom(p, inputs, outputs, init.clone(), init)
    }

    /// A layer with explicit initialisations of its weight and bias.
    pub fn custom(
        p: &Params,
        inputs: usize,
        outputs: usize,
        weight: Init,
        bias: Init,
    ) -> Result<Self> {
        Ok(Self {
            weight: p.get(&[outputs, inputs], "weight", weight)?,
            bias: p.get(&[outputs], "bias", bias)?,
            kernels: p.kernels(),
        })
    }

    /// A layer whose weight starts at zero and whose bias starts at `bias`.
    pub fn zero_with_bias(p: &Params, inputs: usize, bias: Vec<f32>) -> Result<Self> {
        let outputs = bias.len();
        Self::custom(p, inputs, outputs, Init::Zeros, Init::Values(bias))
    }

    /// y = x Wᵀ + b for rows x (rows, inputs) that are one-hot in each of `groups` equal
    /// blocks (a categorical sample): the sum of the selected weight columns, `groups` of
    /// `inputs` per row, scaled by the selected values. `columns` is Wᵀ as (inputs, outputs)
    /// floats (see [`Linear::transposed_weight`]). None when a row is not such a sample: the
    /// caller takes the dense product.
    pub fn forward_one_hot(
        &self,
        x: &[f32],
        groups: usize,
        columns: &[f32],
    ) -> Result<Option<Tensor>> {
        let (outputs, inputs) = self.weight.dims2()?;
        if groups == 0 || !inputs.is_multiple_of(groups) || !x.len().is_multiple_of(inputs) {
            return Ok(None);
        }
        let classes = inputs / groups;
        let rows = x.len() / inputs;
        let bias = self.bias.to_dtype(DType::F32)?.to_vec1::<f32>()?;
        let mut y = Vec::with_capacity(rows * outputs);
        for row in x.chunks(inputs) {
            let start = y.len();
            y.extend_from_slice(&bias);
            let out = &mut y[start..];
            for (g, block) in row.chunks(classes).enumerate() {
                let mut hot = None;
                for (c, &v) in block.iter().enumerate() {
                    if v != 0.0 {
                        if hot.is_some() {
                            return Ok(None);
                        }
                        hot = Some((c, v));
                    }
                }
                let Some((c, v)) = hot else {
                    return Ok(None);
                };
                let column = &columns[(g * classes + c) * outputs..][..outputs];
                for (o, w) in out.iter_mut().zip(column) {
                    *o += v * w;
                }
            }
        }
        Tensor::from_vec(y, (rows, outputs), self.weight.device()).map(Some)
    }

    /// Wᵀ as (inputs, outputs) row-major floats, for [`Linear::forward_one_hot`].
    pub fn transposed_weight(&self) -> Result<Vec<f32>> {
        self.weight
            .to_dtype(DType::F32)?
            .t()?
            .contiguous()?
            .flatten_all()?
            .to_vec1::<f32>()
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let inputs = dims[dims.len() - 1];
        let rows = x.elem_count() / inputs;
        let x = x.reshape((rows, inputs))?;
        let y = match self.kernels {
            Kernels::Fast => linear::linear(&x, &self.weight, &self.bias)?,
            Kernels::Candle => x.matmul(&self.weight.t()?)?.broadcast_add(&self.bias)?,
        };
        let mut out = dims;
        let last = out.len() - 1;
        out[last] = self.weight.dim(0)?;
        y.reshape(out)
    }
}

/// Hidden activation of an [`Mlp`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    Tanh,
    Silu,
}

/// A stack of linear layers with an activation between them; optionally the last layer starts
/// at zero, so the MLP outputs exactly 0 until it has learned something.
#[derive(Clone, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
    activation: Activation,
}

impl Mlp {
    pub fn new(
        p: &Params,
        sizes: &[usize],
        activation: Activation,
        zero_last: bool,
    ) -> Result<Self> {
        let mut layers = Vec::new();
        for i in 0..sizes.len() - 1 {
            let last = i == sizes.len() - 2;
            layers.push(Linear::new(
                &p.pp(&format!("l{i}")),
                sizes[i],
                sizes[i + 1],
                last && zero_last,
            )?);
        }
        Ok(Self { layers, activation })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.forward(&h)?;
            if i + 1 < self.layers.len() {
                h = match self.activation {
                    Activation::Tanh => tanh(&h)?,
                    Activation::Silu => silu(&h)?,
                };
            }
        }
        Ok(h)
    }
}

/// Layer normalisation over the last dimension without affine parameters, composed from ops
/// that keep their gradients (candle's fused LayerNorm drops them).
pub fn layer_norm(x: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(candle_core::D::Minus1)?;
    let centred = x.broadcast_sub(&mean)?;
    let var = centred.sqr()?.mean_keepdim(candle_core::D::Minus1)?;
    centred.broadcast_div(&(var + eps)?.sqrt()?)
}

/// Which kernels run the convolutions and activations of the world model. Both give the same
/// numbers (tests hold them within 1e-4); `Candle` keeps candle 0.11's built-in ops as the
/// reference and for speed comparisons.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Kernels {
    /// Gemm convolutions (`core::kernels::conv`) and the fused SiLU.
    #[default]
    Fast,
    /// candle's `conv2d` / `conv_transpose2d` and `silu`.
    Candle,
}

/// SiLU through the chosen kernels.
pub fn silu_with(x: &Tensor, kernels: Kernels) -> Result<Tensor> {
    match kernels {
        Kernels::Fast => silu(x),
        Kernels::Candle => x.silu(),
    }
}

/// atan(x) for any real x, with gradient: two half-angle reductions
/// atan(x) = 2·atan(x / (1 + √(1 + x²))) bring |x| below tan(π/8) ≈ 0.414, where the odd Taylor
/// series to x¹¹ is accurate to about 1e-6 rad.
pub fn atan(x: &Tensor) -> Result<Tensor> {
    let halve =
        |u: &Tensor| -> Result<Tensor> { u.div(&(u.sqr()?.affine(1.0, 1.0)?.sqrt()? + 1.0)?) };
    let u = halve(&halve(x)?)?;
    let u2 = u.sqr()?;
    // Horner form of u (1 − u²/3 + u⁴/5 − u⁶/7 + u⁸/9 − u¹⁰/11).
    let mut poly = u2.affine(-1.0 / 11.0, 1.0 / 9.0)?;
    for c in [-1.0 / 7.0, 1.0 / 5.0, -1.0 / 3.0, 1.0] {
        poly = (poly * &u2)?.affine(1.0, c)?;
    }
    (poly * u)?.affine(4.0, 0.0)
}

/// A GRU cell (PyTorch's gate layout): r, z = σ(W x + U h + b), n = tanh(W_n x + b_n +
/// r ⊙ (U_n h + b_hn)), h' = (1 − z) ⊙ n + z ⊙ h.
#[derive(Clone, Debug)]
pub struct Gru {
    w_in: Linear,
    w_hidden: Linear,
    hidden: usize,
}

impl Gru {
    pub fn new(p: &Params, inputs: usize, hidden: usize) -> Result<Self> {
        Ok(Self {
            w_in: Linear::new(&p.pp("w_in"), inputs, 3 * hidden, false)?,
            w_hidden: Linear::new(&p.pp("w_hidden"), hidden, 3 * hidden, false)?,
            hidden,
        })
    }

    pub fn hidden(&self) -> usize {
        self.hidden
    }

    /// Runs over `x` of shape (batch, steps, inputs) from h = 0; returns the last hidden state
    /// (batch, hidden).
    pub fn last_state(&self, x: &Tensor) -> Result<Tensor> {
        let (batch, steps, _inputs) = x.dims3()?;
        let hs = self.hidden;
        let mut h = Tensor::zeros((batch, hs), DType::F32, x.device())?;
        for t in 0..steps {
            // Projected step by step: the gradient of a narrow is a zero tensor of its source's
            // full shape, so slicing one (batch, steps, 3·hidden) projection per step would
            // cost steps² · 3·hidden per sample in the backward pass; x has only `inputs`.
            let xi = self.w_in.forward(&x.narrow(1, t, 1)?.squeeze(1)?)?;
            let hh = self.w_hidden.forward(&h)?;
            h = gru_cell(&xi, &hh, &h)?;
        }
        Ok(h)
    }
}

/// Names of the variables that received no gradient, or an all-zero one, in `grads`: candle's
/// fused ops silently cut the graph, so every model keeps a test that this list is empty.
pub fn missing_gradients(
    vars: &BTreeMap<String, Var>,
    grads: &candle_core::backprop::GradStore,
) -> Result<Vec<String>> {
    let mut missing = Vec::new();
    for (name, var) in vars {
        let norm = match grads.get(var.as_tensor()) {
            Some(g) => g.sqr()?.sum_all()?.to_scalar::<f32>()?,
            None => 0.0,
        };
        if norm == 0.0 {
            missing.push(name.clone());
        }
    }
    Ok(missing)
}
