//! Training of the ego-dynamics module on logged driving: Adam (no weight decay) on
//! α_aux·L_aux + α_param·L_param (+ α_cons·L_cons) with global-norm clipping, origins drawn from
//! a seeded stream; or, for a trained module, the imagination encoder alone.

use crate::optim::{clip_scale, grad_norm, Adam, AdamState};
use candle_core::{Result, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{EgoDynamics, RolloutContext};
use crate::replay::Dataset;

/// Losses of one update.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct UpdateLosses {
    pub total: f32,
    pub aux: f32,
    pub param: f32,
    pub consistency: f32,
    pub grad_norm: f32,
}

pub struct Trainer {
    pub model: EgoDynamics,
    optimiser: Adam,
    vars: Vec<Var>,
    origins: Vec<usize>,
    /// The dataset revision `origins` were taken from.
    origins_revision: u64,
    rng: ChaCha8Rng,
    pub updates: usize,
    /// L_aux's rollout, the peak learning rate and the length of the cosine schedule.
    rollout: RolloutContext,
    learning_rate: f64,
    planned: usize,
}

impl Trainer {
    pub fn new(model: EgoDynamics, data: &Dataset) -> Result<Self> {
        let vars: Vec<Var> = model.vars().into_values().collect();
        let c = &model.config;
        let schedule = (c.aux_rollout_context, c.learning_rate, c.updates);
        Self::over(model, vars, data, schedule)
    }

    /// Trains the imagination encoder of `model` alone, for `imagination_updates` at
    /// `imagination_learning_rate`: the identifier and the predictor stay as they are. L_aux
    /// rolls out refreshed, re-encoding through the imagination encoder, so of the losses
    /// α_aux·L_aux (the refreshed rollout's own error) and α_cons·L_cons reach it. `model`
    /// needs an imagination encoder ([`EgoDynamics::with_imagination_encoder`]).
    pub fn imagination_only(model: EgoDynamics, data: &Dataset) -> Result<Self> {
        if model.imagination.is_none() {
            return Err(candle_core::Error::Msg(
                "ego-dynamics: the module has no imagination encoder to train".into(),
            ));
        }
        let vars: Vec<Var> = model
            .vars()
            .into_iter()
            .filter(|(name, _)| name.starts_with("imagination_encoder."))
            .map(|(_, v)| v)
            .collect();
        let c = &model.config;
        // With K_pred = 1 (`single-step`) the rollout reaches no imagined window: nothing to
        // learn, so no updates, and the copy stays the identifier's.
        let updates = if c.k_pred >= 2 {
            c.imagination_updates
        } else {
            0
        };
        let schedule = (
            RolloutContext::Refreshed,
            c.imagination_learning_rate,
            updates,
        );
        Self::over(model, vars, data, schedule)
    }

    fn over(
        model: EgoDynamics,
        vars: Vec<Var>,
        data: &Dataset,
        (rollout, learning_rate, planned): (RolloutContext, f64, usize),
    ) -> Result<Self> {
        let optimiser = Adam::new(vars.clone(), learning_rate)?;
        let origins = data.origins();
        if origins.is_empty() {
            return Err(candle_core::Error::Msg(
                "ego-dynamics: the dataset has no usable rollout origins".into(),
            ));
        }
        let rng = ChaCha8Rng::seed_from_u64(model.config.seed ^ 0x7a41);
        Ok(Self {
            model,
            optimiser,
            vars,
            origins,
            origins_revision: data.revision(),
            rng,
            updates: 0,
            rollout,
            learning_rate,
            planned,
        })
    }

    /// The optimiser's moments and the batch sampler's stream, for checkpoints.
    pub fn state(&self) -> (&AdamState, &ChaCha8Rng) {
        (self.optimiser.state(), &self.rng)
    }

    /// Restores what `state` returned.
    pub fn restore(&mut self, adam: AdamState, rng: ChaCha8Rng, updates: usize) -> Result<()> {
        self.optimiser.load_state(adam)?;
        self.rng = rng;
        self.updates = updates;
        Ok(())
    }

    /// The updates the learning-rate schedule spans (`config.updates`, or
    /// `config.imagination_updates` for the imagination encoder, 0 with K_pred = 1).
    pub fn planned_updates(&self) -> usize {
        self.planned
    }

    /// One update on a fresh random batch; the learning rate follows a cosine decay to 10%
    /// over the planned updates.
    pub fn update(&mut self, data: &Dataset) -> Result<UpdateLosses> {
        let c = &self.model.config;
        let progress = (self.updates as f64 / self.planned.max(1) as f64).min(1.0);
        let lr = self.learning_rate
            * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()));
        self.optimiser.set_learning_rate(lr);
        // A growing replay adds episodes between updates (and a full one drops old ones).
        if data.revision() != self.origins_revision {
            self.origins = data.origins();
            self.origins_revision = data.revision();
        }
        let idx: Vec<usize> = (0..c.batch)
            .map(|_| self.origins[self.rng.random_range(0..self.origins.len())])
            .collect();
        let batch = data.batch(&idx, c.window, c.k_pred, self.model.device())?;
        let (losses, _) = self.model.losses_with(&batch, self.rollout)?;
        let grads = losses.total.backward()?;
        let norm = grad_norm(&self.vars, &grads)?;
        self.optimiser
            .step_scaled(&grads, clip_scale(norm, c.grad_clip))?;
        self.updates += 1;
        Ok(UpdateLosses {
            total: losses.total.to_scalar()?,
            aux: losses.aux.to_scalar()?,
            param: losses.param.to_scalar()?,
            consistency: losses.consistency.to_scalar()?,
            grad_norm: norm as f32,
        })
    }
}
