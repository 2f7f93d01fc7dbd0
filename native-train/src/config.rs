//! The configs of a training run and how the command line changes them: [`TrainConfig`] (with
//! [`RunConfig`] and MoDem's [`DemonstrationConfig`]) and its presets, `--set key=value`
//! overrides of any config ([`with_overrides`]), and the world model's presets ([`preset`]).

use anyhow::{bail, Context, Result};
use dynadreamer_core::agent::AgentConfig;
use dynadreamer_core::egodyn::EgoDynConfig;
use dynadreamer_core::wm::model::WmConfig;
use serde::{Deserialize, Serialize};

/// Everything a training run is: the loop's schedule and the three modules' configs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub run: RunConfig,
    pub wm: WmConfig,
    pub egodyn: EgoDynConfig,
    pub agent: AgentConfig,
}

fn one() -> usize {
    1
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// `urban` or `highway`.
    pub scenario: String,
    pub seed: u64,
    /// Env-step budget.
    pub env_steps: usize,
    /// Steps of random, temporally smooth actions before the first update.
    pub warmup_steps: usize,
    /// Env steps per update of the three modules (the train ratio's inverse).
    pub train_every: usize,
    pub replay_capacity: usize,
    /// Warm-up context K_ctx and horizon H of imagination.
    pub imagination_context: usize,
    pub imagination_horizon: usize,
    /// Rollouts imagined from each start (≥ 1): each draws its own latents and actions, so the
    /// actor and critic see that many times the imagined steps per world-model update.
    #[serde(default = "one")]
    pub imagination_repeats: usize,
    /// At least this many imagination starts per update: beyond the batch's own windows,
    /// K_ctx-step windows drawn uniformly from every replay step whose posterior sample a
    /// world-model batch has seen ([`LatentCache`]). 0: the batch's windows only.
    #[serde(default)]
    pub imagination_starts: usize,
    /// Of the `wm.batch` windows of each world-model update, this many end at the final
    /// transition of a terminated episode drawn uniformly from the replay (the rest are drawn
    /// as before; while the replay holds no terminated episode, all are). Departures and
    /// collisions are a few tenths of a percent of the agent's steps, and uniform windows
    /// leave the continuation head at their base rate (ĉ ≈ 0.996 at them after 1,700 online
    /// updates), so leaving the lane costs nothing in imagination. 0: uniform windows only.
    #[serde(default)]
    pub terminal_windows: usize,
    /// Updates between metric lines.
    pub log_every: usize,
    /// Env steps between checkpoints (written at the next episode boundary).
    pub checkpoint_every: usize,
    /// A folder written by `egodyn train`: the loop then uses that ego-dynamics module, frozen
    /// (its own config and normalisation; the `egodyn` table is replaced by them), instead of
    /// training one from scratch on the replay. Empty: from scratch.
    #[serde(default)]
    pub pretrained_egodyn: String,
    /// The vehicles the agent drives in training: `train-pool` (the paper's 17 randomised
    /// variants) or `scaled-pool` (half the draws also scaled geometrically,
    /// `fleet::scaled_pool_vehicle`), the wider pool an identifier may be trained on.
    #[serde(default = "train_pool")]
    pub vehicles: String,
    /// MoDem's demonstration-accelerated start (off in `paper` and `smoke`; configs written
    /// before it read as off).
    #[serde(default)]
    pub demonstrations: DemonstrationConfig,
}

fn train_pool() -> String {
    "train-pool".into()
}

/// MoDem's recipe (Hansen et al., ICLR 2023) with the privileged expert
/// (`core::sim::expert`) as the demonstrator: expert-plus-noise episodes seed the replay in
/// place of the random warm-up, the world model is pretrained on them alone while the actor is
/// behaviour-cloned on [z_t, h_{t−1}] of the same batches, and a behaviour-cloning term on the
/// demonstration steps of each online batch decays to zero. A deviation from the paper, listed
/// in README's Design section; every field 0 is the paper's start.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemonstrationConfig {
    /// Env steps of demonstration episodes (the episode under way at the mark is finished);
    /// they count towards `run.env_steps`. 0: the random warm-up.
    pub steps: usize,
    /// Largest stationary σ of the Ornstein-Uhlenbeck noise (correlation time 0.25 s) added to
    /// the expert's steering and throttle; each episode draws its σ uniformly from [0, this],
    /// so the replay holds clean driving and recoveries from perturbed states. The actor
    /// clones the expert's own action, never the noise.
    pub noise: f64,
    /// World-model updates on the demonstrations alone, between the last demonstration and
    /// the agent's first step.
    pub pretrain_updates: usize,
    /// Weight of the behaviour-cloning loss −log π(a_expert | z_t, h_{t−1}): one actor step
    /// per pretraining update, then a term of the online actor loss on the batch's
    /// demonstration steps, decaying linearly to `cloning_final_weight` over
    /// `cloning_decay_updates` updates.
    pub cloning_weight: f64,
    pub cloning_decay_updates: usize,
    /// The online cloning weight once the decay is over (configs written before it read 0).
    #[serde(default)]
    pub cloning_final_weight: f64,
    /// DAgger (Ross et al., 2011), as "Learning by Cheating" (Chen et al., CoRL 2019) trains
    /// its sensorimotor driver: the expert also labels every step the agent drives (its advice
    /// leaves the traffic as it was, `Expert::advise`), so the cloning term covers the states
    /// the agent reaches, not only the expert's. A further deviation; off unless set.
    #[serde(default)]
    pub relabel: bool,
}

impl DemonstrationConfig {
    /// The behaviour-cloning weight of online update `update` (counted from 0).
    pub fn cloning_weight_at(&self, update: usize) -> f64 {
        let left = match self.cloning_decay_updates {
            0 => 0.0,
            n => (1.0 - update as f64 / n as f64).max(0.0),
        };
        self.cloning_final_weight + (self.cloning_weight - self.cloning_final_weight) * left
    }
}

impl TrainConfig {
    /// The settings `train` cannot run with, each refused with the reason.
    pub fn check_trainable(&self) -> Result<()> {
        let config = self;
        let rc = &config.run;
        dynadreamer_core::sim::env::Scenario::parse(&rc.scenario).map_err(anyhow::Error::msg)?;
        if dynadreamer_core::sim::env::VehicleChoice::pool(&rc.vehicles).is_none() {
            bail!(
                "run.vehicles `{}`: expected train-pool or scaled-pool",
                rc.vehicles
            );
        }
        if rc.imagination_context == 0
            || rc.imagination_context + rc.imagination_horizon > config.wm.seq_len
        {
            bail!(
            "run.imagination_context {} + run.imagination_horizon {} must be at least 1 and at \
             most wm.seq_len {}: an imagination may not run past the sequence length the world \
             model is trained on (a run saved with a shorter wm.seq_len resumes with \
             --set wm.seq_len={})",
            rc.imagination_context,
            rc.imagination_horizon,
            config.wm.seq_len,
            rc.imagination_context + rc.imagination_horizon
        );
        }
        let dc = &rc.demonstrations;
        if dc.steps == 0
            && (dc.pretrain_updates > 0 || dc.cloning_weight > 0.0 || dc.cloning_final_weight > 0.0)
        {
            bail!(
            "run.demonstrations: pretrain_updates {} and cloning_weight {} need demonstrations \
                 (run.demonstrations.steps is 0)",
            dc.pretrain_updates,
            dc.cloning_weight
        );
        }
        if dc.relabel && dc.cloning_weight <= 0.0 {
            bail!("run.demonstrations.relabel needs a cloning_weight above 0 to use its labels");
        }
        let finite = |x: f64| x >= 0.0 && x.is_finite();
        if !(finite(dc.noise) && finite(dc.cloning_weight) && finite(dc.cloning_final_weight)) {
            bail!(
            "run.demonstrations: noise {}, cloning_weight {} and cloning_final_weight {} must be \
             finite and ≥ 0",
            dc.noise,
            dc.cloning_weight,
            dc.cloning_final_weight
        );
        }
        let pw = config.wm.privileged_weight;
        if !(pw >= 0.0 && pw.is_finite()) {
            bail!("wm.privileged_weight {pw} must be finite and ≥ 0");
        }
        if rc.imagination_repeats == 0 {
            bail!("run.imagination_repeats must be at least 1");
        }
        if rc.terminal_windows > config.wm.batch {
            bail!(
                "run.terminal_windows {} exceeds the world model's batch of {} windows (wm.batch)",
                rc.terminal_windows,
                config.wm.batch
            );
        }
        Ok(())
    }

    /// Preset `name` of `core/presets.toml`, with the `train` command's own overlay.
    pub fn preset(name: &str) -> Result<Self> {
        let mut table =
            dynadreamer_core::presets::table(name, Some("train")).map_err(anyhow::Error::msg)?;
        table.remove("perfect");
        table
            .try_into()
            .with_context(|| format!("core/presets.toml: preset `{name}` for train"))
    }

    pub fn to_toml(&self) -> Result<String> {
        Ok(toml::to_string(self)?)
    }

    /// A config from TOML text; unknown keys are errors naming them.
    pub fn from_toml(text: &str) -> Result<Self> {
        toml::from_str(text).context("config")
    }

    /// Applies `key=value` overrides (`wm.layers=2`, `run.scenario="highway"`): see
    /// [`with_overrides`].
    pub fn with_overrides(&self, sets: &[String]) -> Result<Self> {
        with_overrides(self, sets)
    }
}

/// Applies `key=value` overrides to any config (dotted keys for nested tables): the key must
/// exist and the value must have its type (an integer where a float is expected is fine).
pub fn with_overrides<T>(config: &T, sets: &[String]) -> Result<T>
where
    T: Serialize + serde::de::DeserializeOwned,
{
    let mut root = toml::Value::try_from(config)?;
    for set in sets {
        let (key, raw) = set
            .split_once('=')
            .with_context(|| format!("`--set {set}`: expected key=value"))?;
        let (key, raw) = (key.trim(), raw.trim());
        let mut slot = &mut root;
        for part in key.split('.') {
            slot = slot
                .as_table_mut()
                .and_then(|t| t.get_mut(part))
                .with_context(|| format!("unknown config key `{key}`"))?;
        }
        let parsed: toml::Value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(raw.to_string()));
        let value = match (&*slot, parsed) {
            (toml::Value::Float(_), toml::Value::Integer(i)) => toml::Value::Float(i as f64),
            (old, new) if std::mem::discriminant(old) == std::mem::discriminant(&new) => new,
            (old, _) => bail!(
                "config key `{key}` expects a {}, got `{raw}`",
                old.type_str()
            ),
        };
        *slot = value;
    }
    root.try_into().context("config after --set")
}

pub fn preset(name: &str) -> Result<WmConfig> {
    dynadreamer_core::presets::section(name, "wm").map_err(anyhow::Error::msg)
}
