//! Acting in the real world through the world model (Algorithm `alg:dd-combined`, acting): ψ_t
//! of the real ego state x_t from the step-by-step identifier (Eq. `eq:online-ctx`'s window on
//! real pairs), z_t sampled from the posterior of the BEV, a_t from the actor on [z_t, h_{t−1}],
//! and the token (z_t, a_t, ψ_t) into the KV cache, so each step costs one transformer token.
//! Training, evaluation and the browser demo all act through this one path.

use candle_core::{DType, Device, Result, Tensor};
use rand_chacha::ChaCha8Rng;

use super::actor::Actor;
use crate::egodyn::online::OnlineIdentifier;
use crate::egodyn::EgoDynamics;
use crate::wm::model::{Imagined, Outcomes, RolloutStart, WorldModel};
use crate::wm::transformer::KvCache;

/// The networks that drive.
pub struct Pilot<'a> {
    pub wm: &'a WorldModel,
    /// None in the demo before a policy is trained: someone else (the expert) chooses a_t.
    pub actor: Option<&'a Actor>,
    /// The ego-dynamics module, for variants whose world model reads ψ.
    pub ego: Option<&'a EgoDynamics>,
}

/// What the pilot sees at step t before it acts.
pub struct Observed {
    /// z_t, (1, latent).
    pub z: Tensor,
    /// ψ_t, (1, 1, |ψ|), for variants that read it.
    pub psi: Option<Tensor>,
}

impl Pilot<'_> {
    /// a_t for the BEV `bev` (RGB u8) and ego state x_t; a sample when exploring, else the mean.
    pub fn act(
        &self,
        driver: &mut Driver,
        bev: &[u8],
        state: [f32; 6],
        explore: bool,
        wm_rng: &mut ChaCha8Rng,
        actor_rng: &mut ChaCha8Rng,
    ) -> Result<[f32; 2]> {
        let seen = self.identify(driver, state)?;
        let seen = self.encode(seen, bev, wm_rng)?;
        let action = self.choose(driver, &seen, explore, actor_rng)?;
        self.advance(driver, seen, action)?;
        Ok(action)
    }

    /// ψ_t of x_t (None for STORM); the identifier's θ̂_t is kept in the driver.
    pub fn identify(&self, driver: &mut Driver, state: [f32; 6]) -> Result<Option<Tensor>> {
        let c = &self.wm.config;
        match self.ego.filter(|_| c.variant.uses_psi()) {
            Some(model) => {
                let id = driver
                    .identifier
                    .push(model, state, driver.previous_action)?;
                driver.theta_hat = Some(id.theta_hat);
                Ok(Some(Tensor::from_vec(
                    id.psi,
                    (1, 1, c.context),
                    &Device::Cpu,
                )?))
            }
            None => Ok(None),
        }
    }

    /// z_t ~ posterior of the BEV, beside ψ_t.
    pub fn encode(
        &self,
        psi: Option<Tensor>,
        bev: &[u8],
        wm_rng: &mut ChaCha8Rng,
    ) -> Result<Observed> {
        Ok(Observed {
            z: self.wm.posterior_sample(bev, wm_rng)?,
            psi,
        })
    }

    /// a_t from the actor on [z_t, h_{t−1}] (and ψ_t, for VD-STORM): a clipped sample when
    /// exploring, else the mean.
    pub fn choose(
        &self,
        driver: &Driver,
        seen: &Observed,
        explore: bool,
        actor_rng: &mut ChaCha8Rng,
    ) -> Result<[f32; 2]> {
        let Some(actor) = self.actor else {
            return Err(candle_core::Error::Msg(
                "pilot: no actor weights to choose an action".into(),
            ));
        };
        let psi = seen.psi.as_ref().map(|p| p.squeeze(1)).transpose()?;
        let features = self
            .wm
            .actor_features(&seen.z, &driver.hidden, psi.as_ref())?;
        let a = actor.act(&features, actor_rng, explore)?.to_vec2::<f32>()?;
        Ok([a[0][0], a[0][1]])
    }

    /// Feeds the token (z_t, a_t, ψ_t) whoever chose a_t (the actor or, in the demo, the
    /// expert), and remembers a_t for the next identification step.
    pub fn advance(&self, driver: &mut Driver, seen: Observed, action: [f32; 2]) -> Result<()> {
        let a_t = Tensor::from_slice(&action, (1, 1, 2), &Device::Cpu)?;
        driver.advance(self.wm, seen.z.unsqueeze(1)?, a_t, seen.psi)?;
        driver.previous_action = action;
        Ok(())
    }

    /// `horizon` steps imagined from the driver's current state (its cache and h_t, ψ held at
    /// ψ_t), the actor choosing each imagined action from its mean (without an actor, a_t is
    /// held).
    pub fn imagine(
        &self,
        driver: &Driver,
        horizon: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Option<Imagined>> {
        let Some(start) = driver.rollout_start()? else {
            return Ok(None);
        };
        let held = driver.previous_action;
        let out = self.wm.rollout(
            start,
            horizon,
            Outcomes::Skip,
            rng,
            |h, z, psi| match self.actor {
                Some(actor) => Ok(actor
                    .dist(&self.wm.actor_features(z, h, psi)?)?
                    .mean
                    .detach()),
                None => Tensor::from_slice(&held, (1, 2), h.device()),
            },
            |p, _a, _alive| Ok(p.clone()),
        )?;
        Ok(Some(out))
    }
}

/// One episode's acting state: KV cache, tokens, h, the identifier's window.
pub struct Driver {
    cache: KvCache,
    /// Tokens (z, a, ψ) of the episode so far, for rebuilding a full cache.
    tokens: Vec<(Tensor, Tensor, Option<Tensor>)>,
    /// h of the last token, (1, width); zeros before the first.
    hidden: Tensor,
    identifier: OnlineIdentifier,
    /// a_{t−1}, the action paired with x_t in the identifier's window.
    pub previous_action: [f32; 2],
    /// θ̂ of the identifier's latest step.
    pub theta_hat: Option<[f32; 7]>,
}

impl Driver {
    /// The step-by-step identifier's window of this episode.
    pub fn identifier(&self) -> &OnlineIdentifier {
        &self.identifier
    }

    pub fn new(width: usize, device: &Device) -> Result<Self> {
        Ok(Self {
            cache: KvCache::new(),
            tokens: Vec::new(),
            hidden: Tensor::zeros((1, width), DType::F32, device)?,
            identifier: OnlineIdentifier::new(),
            previous_action: [0.0; 2],
            theta_hat: None,
        })
    }

    /// h_t of the last token fed, (1, width): what the reward and continuation heads read
    /// for the transition out of x_t.
    pub fn hidden(&self) -> &Tensor {
        &self.hidden
    }

    /// Tokens fed so far this episode.
    pub fn steps(&self) -> usize {
        self.tokens.len()
    }

    /// The start of an imagination from the last `k` real tokens alone, run through the
    /// transformer in one pass (`WorldModel::warm_up`), as training starts each imagination from
    /// `run.imagination_context` replayed tokens; None before the first token.
    pub fn rollout_start_from_last(
        &self,
        wm: &WorldModel,
        k: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Option<RolloutStart>> {
        if self.tokens.is_empty() || k == 0 {
            return Ok(None);
        }
        let recent = &self.tokens[self.tokens.len().saturating_sub(k)..];
        let z = Tensor::cat(&recent.iter().map(|t| &t.0).collect::<Vec<_>>(), 1)?;
        let actions = Tensor::cat(&recent.iter().map(|t| &t.1).collect::<Vec<_>>(), 1)?;
        let psi = recent
            .iter()
            .map(|t| t.2.as_ref())
            .collect::<Option<Vec<_>>>()
            .map(|p| Tensor::cat(&p, 1))
            .transpose()?;
        let start = wm.warm_up(
            crate::wm::model::WarmUp {
                context: crate::wm::model::ContextInput::Latents(&z),
                actions: &actions,
                psi: psi.as_ref(),
            },
            rng,
        )?;
        Ok(Some(start))
    }

    /// The state an imagined rollout continues from (None before the first token).
    pub fn rollout_start(&self) -> Result<Option<RolloutStart>> {
        let Some((_, _, psi)) = self.tokens.last() else {
            return Ok(None);
        };
        Ok(Some(RolloutStart {
            cache: self.cache.clone(),
            hidden: self.hidden.clone(),
            psi: psi.as_ref().map(|p| p.squeeze(1)).transpose()?,
            last_action: Tensor::from_slice(&self.previous_action, (1, 2), self.hidden.device())?,
        }))
    }

    /// Feeds the token (z_t, a_t, ψ_t), each (1, 1, ·); a full cache restarts from the most
    /// recent half of the episode's tokens in one parallel pass.
    fn advance(
        &mut self,
        wm: &WorldModel,
        z: Tensor,
        a: Tensor,
        psi: Option<Tensor>,
    ) -> Result<()> {
        self.tokens.push((z.clone(), a.clone(), psi.clone()));
        let limit = wm.config.seq_len;
        let (zs, acts, psis) = if self.cache.len() + 1 > limit {
            self.cache = KvCache::new();
            let recent = &self.tokens[self.tokens.len() - limit / 2..];
            let zs: Vec<Tensor> = recent.iter().map(|t| t.0.clone()).collect();
            let acts: Vec<Tensor> = recent.iter().map(|t| t.1.clone()).collect();
            let psis: Option<Vec<Tensor>> = recent.iter().map(|t| t.2.clone()).collect();
            (
                Tensor::cat(&zs, 1)?,
                Tensor::cat(&acts, 1)?,
                psis.map(|p| Tensor::cat(&p, 1)).transpose()?,
            )
        } else {
            (z, a, psi)
        };
        let tokens = wm.embed(&zs, &acts, psis.as_ref())?;
        let h = wm.sequence(&tokens, psis.as_ref(), &mut self.cache)?;
        let last = h.dim(1)? - 1;
        self.hidden = h.narrow(1, last, 1)?.squeeze(1)?.detach();
        Ok(())
    }
}
