//! Online use of the ego-dynamics module.
//!
//! - [`OnlineIdentifier`]: one (x_t, a_{t−1}) at a time in, ψ_t and θ̂_t out. It keeps the last K
//!   pairs in a ring and re-encodes that window (both stages) each step: fixed work per step,
//!   independent of the episode's length (the window is the paper's definition of ψ_t, so a
//!   running GRU state would compute something else).
//! - [`ImaginedContext`]: the imagination-time update of Eq. `eq:online-ctx`, batched:
//!   x̂_{t+1} = f(ψ_t, x̂_t, a_t; θ̂_t), the window slides with the imagined state and the
//!   executed action, ψ_{t+1}, θ̂_{t+1} = Enc(W_{t+1}, φ_phys(W_{t+1}; θ̂_t)); an alive mask holds
//!   ψ and θ̂ of terminated samples at their last live value.

use std::collections::VecDeque;

use candle_core::{Result, Tensor};

use super::{slide_window, EgoDynamics, ACTION_DIM, STATE_DIM, THETA_DIM};

/// What the identifier reports each step.
#[derive(Clone, Debug, PartialEq)]
pub struct Identified {
    pub psi: Vec<f32>,
    pub theta_hat: [f32; THETA_DIM],
}

/// Step-by-step identification over a sliding window of K pairs.
#[derive(Clone, Debug, Default)]
pub struct OnlineIdentifier {
    pairs: VecDeque<([f32; STATE_DIM], [f32; ACTION_DIM])>,
    // Flat scratch buffers reused every step.
    states: Vec<f32>,
    actions: Vec<f32>,
}

impl OnlineIdentifier {
    pub fn new() -> Self {
        Self::default()
    }

    /// Forgets the window (call at every episode start).
    pub fn reset(&mut self) {
        self.pairs.clear();
    }

    /// Feeds x_t and the action a_{t−1} that led to it (zeros at the episode's first state).
    /// Non-finite inputs are an error and leave the window unchanged.
    pub fn push(
        &mut self,
        model: &EgoDynamics,
        state: [f32; STATE_DIM],
        previous_action: [f32; ACTION_DIM],
    ) -> Result<Identified> {
        if state.iter().chain(&previous_action).any(|x| !x.is_finite()) {
            return Err(candle_core::Error::Msg(format!(
                "ego-dynamics: non-finite input state {state:?} / action {previous_action:?}"
            )));
        }
        let k = model.config.window;
        if self.pairs.is_empty() {
            // Pad with the first pair, as the training windows do.
            self.pairs
                .extend(std::iter::repeat_n((state, [0.0; ACTION_DIM]), k));
        } else {
            self.pairs.pop_front();
            self.pairs.push_back((state, previous_action));
        }
        self.states.clear();
        self.actions.clear();
        for (s, a) in &self.pairs {
            self.states.extend_from_slice(s);
            self.actions.extend_from_slice(a);
        }
        let device = model.device();
        let states = Tensor::from_slice(&self.states, (1, k, STATE_DIM), device)?;
        let actions = Tensor::from_slice(&self.actions, (1, k, ACTION_DIM), device)?;
        let encoded = model.encode(&states, &actions)?;
        let theta = encoded.theta_hat.flatten_all()?.to_vec1::<f32>()?;
        Ok(Identified {
            psi: encoded.psi.flatten_all()?.to_vec1::<f32>()?,
            theta_hat: std::array::from_fn(|i| theta[i]),
        })
    }

    /// The window's actions (1, K, 2), oldest first (a_{t−1} last), as the last push left them
    /// in its scratch buffer; None before the first push.
    pub fn window_actions(&self, device: &candle_core::Device) -> Result<Option<Tensor>> {
        if self.pairs.is_empty() {
            return Ok(None);
        }
        Tensor::from_slice(&self.actions, (1, self.pairs.len(), ACTION_DIM), device).map(Some)
    }
}

/// The batched ego-dynamics state of an imagination rollout.
#[derive(Clone, Debug)]
pub struct ImaginedContext {
    /// The window W_t: (batch, K, 6) states and (batch, K, 2) actions.
    pub states: Tensor,
    pub actions: Tensor,
    /// x̂_t (batch, 6).
    pub state: Tensor,
    /// ψ_t (batch, |ψ|) and θ̂_t (batch, 7).
    pub psi: Tensor,
    pub theta_hat: Tensor,
}

impl EgoDynamics {
    /// Algorithm `alg:dd-combined`, imagination start: ψ from the real context window with
    /// φ_phys(W; θ_nom), and x̂ = the window's last real state. Everything is detached: the
    /// agent's imagination sends no gradient into the module.
    pub fn imagination_start(&self, states: &Tensor, actions: &Tensor) -> Result<ImaginedContext> {
        let (batch, k, _s) = states.dims3()?;
        let nominal = self
            .norm
            .theta_nom_tensor(self.device())?
            .repeat((batch, 1))?;
        let encoded = self.encode_with(states, actions, &nominal)?;
        Ok(ImaginedContext {
            states: states.detach(),
            actions: actions.detach(),
            state: states.narrow(1, k - 1, 1)?.squeeze(1)?.detach(),
            psi: encoded.psi.detach(),
            theta_hat: encoded.theta_hat.detach(),
        })
    }

    /// Eq. `eq:online-ctx` for executed actions a_t (batch, 2). `alive` (batch, 1) of 1/0 holds
    /// ψ and θ̂ of samples with alive = 0 at their current value.
    pub fn imagine_step(
        &self,
        ctx: &ImaginedContext,
        action: &Tensor,
        alive: Option<&Tensor>,
    ) -> Result<ImaginedContext> {
        let (_batch, _k, _s) = ctx.states.dims3()?;
        let recent = self.recent_actions(&ctx.actions)?;
        let next = self
            .predict(&ctx.psi, &ctx.state, action, &recent, &ctx.theta_hat)?
            .detach();
        let states = slide_window(&ctx.states, &next)?;
        let actions = slide_window(&ctx.actions, action)?;
        let encoded = self.reencode(&states, &actions, &ctx.theta_hat)?;
        let (mut psi, mut theta_hat) = (encoded.psi.detach(), encoded.theta_hat.detach());
        if let Some(alive) = alive {
            let dead = alive.affine(-1.0, 1.0)?;
            let hold = |new: &Tensor, old: &Tensor| -> Result<Tensor> {
                new.broadcast_mul(alive)? + old.broadcast_mul(&dead)?
            };
            psi = hold(&psi, &ctx.psi)?;
            theta_hat = hold(&theta_hat, &ctx.theta_hat)?;
        }
        Ok(ImaginedContext {
            states,
            actions,
            state: next,
            psi,
            theta_hat,
        })
    }
}
