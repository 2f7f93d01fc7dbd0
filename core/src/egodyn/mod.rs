//! The ego-dynamics encoder-decoder (paper Section III-A, Algorithm `alg:vd-encdec`; DESIGN.md
//! §4): online chassis identification with a physics-informed neural ODE.
//!
//! - [`encoder`]: φ_phys (Eq. `eq:phys-feat`), the GRU context encoder and the tanh-bounded
//!   log-space parameter head, run in two weight-shared stages (θ_nom, then θ̂⁽¹⁾).
//! - [`tire`]: the neural tire (Eq. `eq:neural-tire`).
//! - [`ode`]: slip angles (Eq. `eq:slip-angles`) and the bicycle ODE (Eq. `eq:bicycle-ode`)
//!   with Euler substeps.
//! - [`predictor`]: the dynamics predictor with its zero-initialised residual (Eq. `eq:dynpred`).
//! - [`loss`]: L_aux (Eq. `eq:aux-loss`) and L_param (Eq. `eq:param-loss`).
//! - [`online`]: the step-by-step identifier and the imagination-time update
//!   (Eq. `eq:online-ctx`).
//! - [`data`]: logged driving (expert with exploratory noise) as safetensors bytes, and batches.
//!
//! Decision the paper leaves open: a window W_t pairs each state x_τ with the action a_{τ−1}
//! that produced it (a_{−1} = 0), so ψ_t is known before a_t is chosen: the actor and the world
//! model's token at t can both use it, and the predictor then maps (ψ_t, x_t, a_t) to x_{t+1}.
//! Windows shorter than K at an episode start repeat their first pair.

pub mod actuator;
pub mod data;
pub mod encoder;
pub mod loss;
pub mod ode;
pub mod online;
pub mod predictor;
pub mod tire;
pub mod train;

use std::collections::HashMap;

use candle_core::{DType, Device, Result, Tensor};
use serde::{Deserialize, Serialize};

pub use crate::nn::Params;
use crate::sim::fleet;

pub use crate::sim::chassis::{ACTION_DIM, STATE_DIM};
pub use crate::sim::theta::{theta_f32, THETA_DIM};

/// Which model the same code builds (DESIGN.md §4 ablations).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// Physics features, parameter head, neural tire, bicycle ODE, residual; K_pred = 5.
    Full,
    /// A pure residual MLP predictor: no φ_phys, no parameter head, no L_param.
    NoOde,
    /// The full model trained with K_pred = 1.
    SingleStep,
}

impl Variant {
    pub fn parse(name: &str) -> std::result::Result<Self, String> {
        match name {
            "full" => Ok(Self::Full),
            "no-ode" => Ok(Self::NoOde),
            "single-step" => Ok(Self::SingleStep),
            other => Err(format!(
                "unknown ego-dynamics variant `{other}`; choose full, no-ode or single-step"
            )),
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Self::Full => "full",
            Self::NoOde => "no-ode",
            Self::SingleStep => "single-step",
        }
    }

    /// Whether the model has φ_phys, the parameter head and the ODE.
    pub fn physics(&self) -> bool {
        !matches!(self, Self::NoOde)
    }
}

/// Sizes, loss weights and optimiser settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EgoDynConfig {
    pub variant: Variant,
    /// Context window K (steps).
    pub window: usize,
    /// |ψ|.
    pub context: usize,
    pub gru_hidden: usize,
    /// Hidden width of the parameter head and the residual MLP.
    pub head_hidden: usize,
    /// Hidden width of the neural tire's two tanh layers.
    pub tire_hidden: usize,
    /// Prediction horizon K_pred of L_aux (steps).
    pub k_pred: usize,
    /// Euler substeps per 0.1 s step.
    pub substeps: usize,
    /// Fixed acceleration limit a_max of F_xr = a_acc·m·a_max (m/s²).
    pub a_max: f64,
    pub alpha_aux: f64,
    pub alpha_param: f64,
    pub learning_rate: f64,
    pub batch: usize,
    /// Training updates.
    pub updates: usize,
    /// Global-norm gradient clip.
    pub grad_clip: f64,
    pub seed: u64,
    /// H: the executed actions a_{t−H} … a_{t−1} before a_t that the residual also reads (0 in
    /// the paper). They carry the actuator state (steering, drivetrain and brake lags) that x_t
    /// does not, and are exact in an open-loop rollout, where x̂ is not.
    #[serde(default)]
    pub action_history: usize,
    /// The residual reads only the velocities (vx, vy, ω) of x_t, not its accelerations (the
    /// ODE reads only those too): in a rollout the predicted accelerations are the least
    /// accurate part of x̂, and with the action history they add little at one step.
    #[serde(default)]
    pub residual_velocities_only: bool,
    /// The head predicts the dynamic index k = I_z/(m·lf·lr) and Î_z = k̂·m̂·l̂f·l̂r, instead of a
    /// free I_z (the paper): see [`encoder`].
    #[serde(default)]
    pub iz_from_dynamic_index: bool,
    /// The residual also reads the age of ψ_t and θ̂_t: the steps between the window's end and
    /// the state it steps from (0 online and in imagination, which re-encode every step; k in
    /// the k-th step of an open-loop rollout). With the action history it can then carry the
    /// actuator state that ψ_t encodes forward through the executed actions.
    #[serde(default)]
    pub residual_reads_context_age: bool,
    /// ψ and θ̂ along L_aux's rollout: held at the origin's (the paper) or refreshed every step
    /// from the imagined window, as imagination refreshes them (Eq. `eq:online-ctx`).
    #[serde(default)]
    pub aux_rollout_context: RolloutContext,
    /// The ODE reads the actions through first-order steering, drive and brake lags with learnt
    /// time constants, their states rebuilt from the action history ([`actuator`]); the paper
    /// (and the `paper` preset) applies a_t instantly. Needs `action_history` ≥ 1.
    #[serde(default)]
    pub actuator_lags: bool,
    /// With `actuator_lags`, the drive and the brake also get a learnt gain each on a_max
    /// ([`actuator`]); the paper's a_max serves both.
    #[serde(default)]
    pub actuator_gains: bool,
    /// α_cons, the weight of L_cons ([`loss`]): the encoder reads a window ending in predicted
    /// states as it reads the real one; 0 (off) in the paper.
    #[serde(default)]
    pub alpha_consistency: f64,
    /// Updates of the imagination encoder (0: none, one encoder reads real and imagined windows
    /// alike, as in the paper). With some, imagined windows (Eq. `eq:online-ctx`'s re-encoding,
    /// the refreshed rollouts and L_cons's Ŵ) are read by a second encoder of the identifier's
    /// shape: after the identifier's `updates`, it starts as a copy of the identifier and trains
    /// alone for this many updates on α_aux·L_aux over the refreshed rollout (through itself)
    /// plus α_cons·L_cons ([`train::Trainer::imagination_only`]). The identifier and the
    /// predictor are left as they were, so H1 and identification do not change.
    #[serde(default)]
    pub imagination_updates: usize,
    /// Peak learning rate of those updates (cosine decay to 10 %, as the identifier's).
    #[serde(default = "default_imagination_learning_rate")]
    pub imagination_learning_rate: f64,
}

fn default_imagination_learning_rate() -> f64 {
    3e-4
}

/// How ψ and θ̂ evolve along an open-loop rollout.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RolloutContext {
    /// Held at ψ_t, θ̂_t of the origin (L_aux in the paper).
    #[default]
    Fixed,
    /// Re-encoded every step from the window slid over the imagined states and the executed
    /// actions (Eq. `eq:online-ctx`): how imagination and the paper's H1/H3/H5 figures roll out.
    Refreshed,
}

impl EgoDynConfig {
    /// The paper's sizes (K = 16, |ψ| = 32, GRU 128, K_pred = 5).
    pub fn paper() -> Self {
        crate::presets::builtin("paper", "egodyn")
    }

    /// The paper's sizes with an update budget that trains in under 30 minutes here, and the
    /// choices that measured better here (results/egodyn/README.md, by topic): the
    /// residual reads the last 8 executed actions and only the velocities of x_t, L_aux rolls
    /// out K_pred = 12 steps, α_param = 0.3, the ODE reads the actions through learnt
    /// actuator lags and drive/brake gains, and an imagination encoder reads imagined windows
    /// after 1000 updates of its own, with α_cons = 1 in them (the imagination encoder). With
    /// `imagination_updates = 0` that α_cons would weigh L_cons on the shared encoder.
    pub fn cpu() -> Self {
        crate::presets::builtin("cpu", "egodyn")
    }

    /// Tiny, for tests: seconds.
    pub fn smoke() -> Self {
        crate::presets::builtin("smoke", "egodyn")
    }

    pub fn preset(name: &str) -> std::result::Result<Self, String> {
        crate::presets::section(name, "egodyn")
    }

    /// Applies the variant's fixed choices (single-step means K_pred = 1).
    pub fn with_variant(mut self, variant: Variant) -> Self {
        self.variant = variant;
        if variant == Variant::SingleStep {
            self.k_pred = 1;
        }
        self
    }
}

/// Fixed normalisation, stored next to the weights: per-component state scales, θ_nom and the
/// per-parameter log bounds b of the parameter head.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normaliser {
    pub state_scale: [f32; STATE_DIM],
    pub theta_nom: [f32; THETA_DIM],
    pub theta_bound: [f32; THETA_DIM],
}

impl Normaliser {
    /// θ_nom = geometric mean of the training fleet's base θ*; b = the largest |ln(θ*/θ_nom)|
    /// over the whole fleet (zero-shot pair included) plus the randomisation range ln 1.5 and a
    /// 0.2 margin, so that both zero-shot vehicles lie inside the head's range.
    pub fn from_fleet(state_scale: [f32; STATE_DIM]) -> Self {
        let theta = |v: &fleet::VehicleSpec| fleet::VehicleInstance::nominal(v).theta().to_array();
        let pool = fleet::training_pool();
        let mut log_mean = [0.0f64; THETA_DIM];
        for v in &pool {
            for (k, x) in theta(v).iter().enumerate() {
                log_mean[k] += x.ln() / pool.len() as f64;
            }
        }
        let mut bound = [0.0f64; THETA_DIM];
        for v in fleet::fleet() {
            for (k, x) in theta(&v).iter().enumerate() {
                bound[k] = bound[k].max((x.ln() - log_mean[k]).abs());
            }
        }
        Self {
            state_scale,
            theta_nom: log_mean.map(|l| l.exp() as f32),
            theta_bound: bound.map(|b| (b + 1.5f64.ln() + 0.2) as f32),
        }
    }

    pub fn state_scale_tensor(&self, device: &Device) -> Result<Tensor> {
        Tensor::from_slice(&self.state_scale, (1, STATE_DIM), device)
    }

    pub fn theta_nom_tensor(&self, device: &Device) -> Result<Tensor> {
        Tensor::from_slice(&self.theta_nom, (1, THETA_DIM), device)
    }

    fn to_tensors(&self, device: &Device) -> Result<Vec<(String, Tensor)>> {
        Ok(vec![
            (
                "norm.state_scale".into(),
                Tensor::from_slice(&self.state_scale, STATE_DIM, device)?,
            ),
            (
                "norm.theta_nom".into(),
                Tensor::from_slice(&self.theta_nom, THETA_DIM, device)?,
            ),
            (
                "norm.theta_bound".into(),
                Tensor::from_slice(&self.theta_bound, THETA_DIM, device)?,
            ),
        ])
    }

    fn from_tensors(tensors: &HashMap<String, Tensor>) -> Result<Self> {
        let read = |name: &str, n: usize| -> Result<Vec<f32>> {
            let t = crate::nn::weight_named(tensors, name)?;
            if t.elem_count() != n {
                return Err(candle_core::Error::Msg(format!(
                    "weights: tensor `{name}` has {} values, expected {n}",
                    t.elem_count()
                )));
            }
            t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()
        };
        let s = read("norm.state_scale", STATE_DIM)?;
        let n = read("norm.theta_nom", THETA_DIM)?;
        let b = read("norm.theta_bound", THETA_DIM)?;
        Ok(Self {
            state_scale: std::array::from_fn(|i| s[i]),
            theta_nom: std::array::from_fn(|i| n[i]),
            theta_bound: std::array::from_fn(|i| b[i]),
        })
    }
}

/// The whole ego-dynamics module.
pub struct EgoDynamics {
    pub config: EgoDynConfig,
    pub norm: Normaliser,
    pub encoder: encoder::Encoder,
    pub predictor: predictor::Predictor,
    /// The encoder of imagined windows, where `config.imagination_updates` > 0.
    pub imagination: Option<encoder::Encoder>,
    params: Params,
    device: Device,
}

/// Output of the two-stage encoding of a batch of windows.
pub struct Encoded {
    /// ψ_t, (batch, |ψ|).
    pub psi: Tensor,
    /// θ̂_t, (batch, 7); θ_nom for the `no-ode` variant.
    pub theta_hat: Tensor,
}

impl EgoDynamics {
    /// A freshly initialised module (seeded from `config.seed`).
    pub fn new(config: EgoDynConfig, norm: Normaliser, device: &Device) -> Result<Self> {
        let params = Params::seeded(config.seed, device);
        Self::build(config, norm, params, device)
    }

    /// Loads weights saved by [`EgoDynamics::to_safetensors`]; a truncated buffer, a missing or
    /// misshapen tensor is an error naming what is wrong.
    pub fn from_safetensors(config: EgoDynConfig, bytes: &[u8], device: &Device) -> Result<Self> {
        let tensors = candle_core::safetensors::load_buffer(bytes, device).map_err(|e| {
            candle_core::Error::Msg(format!("weights: unreadable safetensors ({e})"))
        })?;
        let norm = Normaliser::from_tensors(&tensors)?;
        let params = Params::loaded(tensors, device);
        Self::build(config, norm, params, device)
    }

    fn build(
        config: EgoDynConfig,
        norm: Normaliser,
        params: Params,
        device: &Device,
    ) -> Result<Self> {
        if config.action_history > config.window {
            return Err(candle_core::Error::Msg(format!(
                "ego-dynamics config: action_history {} exceeds the window {}",
                config.action_history, config.window
            )));
        }
        if config.actuator_lags && config.action_history == 0 {
            return Err(candle_core::Error::Msg(
                "ego-dynamics config: actuator_lags needs action_history ≥ 1 (the lags' state \
                 is rebuilt from the executed actions)"
                    .into(),
            ));
        }
        if config.actuator_gains && !config.actuator_lags {
            return Err(candle_core::Error::Msg(
                "ego-dynamics config: actuator_gains needs actuator_lags".into(),
            ));
        }
        let encoder = encoder::Encoder::new(&params.pp("encoder"), &config)?;
        let predictor = predictor::Predictor::new(&params.pp("predictor"), &config, &norm)?;
        // Built last, so the identifier and the predictor draw the same initial weights with
        // and without it.
        let imagination = (config.imagination_updates > 0)
            .then(|| encoder::Encoder::new(&params.pp("imagination_encoder"), &config))
            .transpose()?;
        Ok(Self {
            config,
            norm,
            encoder,
            predictor,
            imagination,
            params,
            device: device.clone(),
        })
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The same module, under `config` (whose `imagination_updates` > 0 and whose other fields
    /// keep the networks' shapes), with an imagination encoder that starts as a copy of the
    /// identifier, for [`train::Trainer::imagination_only`].
    pub fn with_imagination_encoder(&self, config: EgoDynConfig) -> Result<Self> {
        if config.imagination_updates == 0 {
            return Err(candle_core::Error::Msg(
                "ego-dynamics: an imagination encoder needs imagination_updates > 0".into(),
            ));
        }
        let bytes = self.to_safetensors()?;
        let mut tensors = candle_core::safetensors::load_buffer(&bytes, &self.device)?;
        let copies: Vec<(String, Tensor)> = tensors
            .iter()
            .filter_map(|(name, t)| {
                name.strip_prefix("encoder.")
                    .map(|rest| (format!("imagination_encoder.{rest}"), t.clone()))
            })
            .collect();
        tensors.extend(copies);
        Self::build(
            config,
            self.norm.clone(),
            Params::loaded(tensors, &self.device),
            &self.device,
        )
    }

    /// The parameter head's range θ_nom · exp(∓b): (lowest, highest) per parameter.
    pub fn theta_range(&self) -> ([f32; THETA_DIM], [f32; THETA_DIM]) {
        let bound = self.encoder.theta_log_bounds(&self.norm);
        let at =
            |sign: f32| std::array::from_fn(|k| self.norm.theta_nom[k] * (sign * bound[k]).exp());
        (at(-1.0), at(1.0))
    }

    /// Every trainable parameter by name.
    pub fn vars(&self) -> std::collections::BTreeMap<String, candle_core::Var> {
        self.params.vars()
    }

    /// Weights and normalisation as safetensors bytes.
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        self.params
            .to_safetensors(self.norm.to_tensors(&self.device)?)
    }

    /// Algorithm `alg:vd-encdec` lines 1-5: two weight-shared encoding stages over windows of
    /// shape (batch, K, 6) states and (batch, K, 2) actions.
    pub fn encode(&self, states: &Tensor, actions: &Tensor) -> Result<Encoded> {
        let (batch, _k, _s) = states.dims3()?;
        let nominal = self
            .norm
            .theta_nom_tensor(&self.device)?
            .repeat((batch, 1))?;
        let first = self.stage(&self.encoder, states, actions, &nominal)?;
        if !self.config.variant.physics() {
            return Ok(first);
        }
        self.stage(&self.encoder, states, actions, &first.theta_hat)
    }

    /// One identifier stage with given θ on a real window (Algorithm `alg:dd-combined`'s
    /// imagination start uses θ_nom).
    pub fn encode_with(
        &self,
        states: &Tensor,
        actions: &Tensor,
        theta: &Tensor,
    ) -> Result<Encoded> {
        self.stage(&self.encoder, states, actions, theta)
    }

    /// One stage on an imagined window with θ̂_t (Eq. `eq:online-ctx`, second line): by the
    /// imagination encoder where there is one, else by the identifier.
    pub fn reencode(&self, states: &Tensor, actions: &Tensor, theta: &Tensor) -> Result<Encoded> {
        let encoder = self.imagination.as_ref().unwrap_or(&self.encoder);
        self.stage(encoder, states, actions, theta)
    }

    /// φ_phys from `theta`, then ψ and θ̂; the `no-ode` variant reads no φ_phys and keeps
    /// θ̂ = θ_nom.
    fn stage(
        &self,
        encoder: &encoder::Encoder,
        states: &Tensor,
        actions: &Tensor,
        theta: &Tensor,
    ) -> Result<Encoded> {
        if !self.config.variant.physics() {
            let (batch, _k, _s) = states.dims3()?;
            return Ok(Encoded {
                psi: encoder.context(states, actions, None, &self.norm)?,
                theta_hat: self
                    .norm
                    .theta_nom_tensor(&self.device)?
                    .repeat((batch, 1))?,
            });
        }
        encoder.encode(states, actions, theta, &self.norm)
    }

    /// One predictor step x̂_{t+1} = f(ψ, x_t, a_t, a_{t−H..t−1}; θ̂) for (batch, 6) states,
    /// (batch, 2) actions and the [`RecentActions`] before a_t.
    pub fn predict(
        &self,
        psi: &Tensor,
        state: &Tensor,
        action: &Tensor,
        recent: &RecentActions,
        theta: &Tensor,
    ) -> Result<Tensor> {
        self.predictor
            .forward(psi, state, action, recent, theta, &self.norm, &self.config)
    }

    /// The last `action_history` actions of windows (batch, K, 2): those before a_t when the
    /// window ends at x_t (it pairs x_t with a_{t−1}).
    pub fn recent_actions(&self, window_actions: &Tensor) -> Result<RecentActions> {
        let h = self.config.action_history;
        let k = window_actions.dim(1)?;
        Ok(RecentActions {
            actions: (h > 0)
                .then(|| window_actions.narrow(1, k - h, h))
                .transpose()?,
            context_age: 0,
        })
    }
}

/// A window (batch, K, d) slid one step: its oldest entry dropped, `x` (batch, d) appended.
pub(crate) fn slide_window(window: &Tensor, x: &Tensor) -> Result<Tensor> {
    let k = window.dim(1)?;
    Tensor::cat(&[window.narrow(1, 1, k - 1)?, x.unsqueeze(1)?], 1)
}

/// What happened since the window that gave ψ_t: the H executed actions before the current
/// one, (batch, H, 2) oldest first (none when `action_history` = 0), and the number of steps
/// taken since the window ended.
#[derive(Clone, Debug)]
pub struct RecentActions {
    pub actions: Option<Tensor>,
    pub context_age: usize,
}

impl RecentActions {
    /// The recent actions one step later, once `action` (batch, 2) has been executed.
    pub fn after(&self, action: &Tensor) -> Result<Self> {
        let actions = match &self.actions {
            None => None,
            Some(recent) => {
                let h = recent.dim(1)?;
                Some(Tensor::cat(
                    &[recent.narrow(1, 1, h - 1)?, action.unsqueeze(1)?],
                    1,
                )?)
            }
        };
        Ok(Self {
            actions,
            context_age: self.context_age + 1,
        })
    }
}
