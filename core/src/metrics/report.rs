//! What `dynadreamer eval` and `python/baselines/sac.py` write and `dynadreamer tables` and
//! `report` read: the per-condition metrics of `eval.json` ([`EvalReport`],
//! [`ConditionMetrics`], [`StateMae`]) and the episode traces of `eval_traces.json`
//! ([`EpisodeTrace`]), with the serde helpers that keep unmeasured figures (NaN) as null.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// Unmeasurable figures are NaN in memory and null in eval.json (JSON has no NaN).
fn nullable<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// A figure an older eval.json does not hold reads as unmeasured.
fn unmeasured() -> f64 {
    f64::NAN
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct StateMae {
    #[serde(deserialize_with = "nullable")]
    pub h1: f64,
    #[serde(deserialize_with = "nullable")]
    pub h3: f64,
    #[serde(deserialize_with = "nullable")]
    pub h5: f64,
}

/// One condition's metrics (the fields of the issue's `eval.json`, then the breakdowns of the
/// paper's Table tab:param_detail and Fig. fig:lowdim_comp).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct ConditionMetrics {
    pub episodes: usize,
    #[serde(deserialize_with = "nullable")]
    pub success: f64,
    #[serde(deserialize_with = "nullable")]
    pub collision: f64,
    #[serde(deserialize_with = "nullable")]
    pub out_of_lane: f64,
    #[serde(deserialize_with = "nullable")]
    pub timeout: f64,
    #[serde(deserialize_with = "nullable")]
    pub reward: f64,
    #[serde(deserialize_with = "nullable")]
    pub heading_error: f64,
    #[serde(deserialize_with = "nullable")]
    pub lateral_deviation: f64,
    #[serde(deserialize_with = "nullable")]
    pub jerk: f64,
    #[serde(deserialize_with = "nullable")]
    pub speed: f64,
    #[serde(deserialize_with = "nullable")]
    pub psnr: f64,
    #[serde(deserialize_with = "nullable")]
    pub bev_mae: f64,
    #[serde(deserialize_with = "nullable")]
    pub kl: f64,
    /// The world model's continuation head ĉ_t = P(x_{t+1} is not terminal) on the driven
    /// episodes: mean over the transitions into a terminal state (collision, out of lane,
    /// arrival; ideal 0) and over every other transition (ideal 1). Imagined returns see an
    /// episode end only through ĉ.
    #[serde(default = "unmeasured", deserialize_with = "nullable")]
    pub continue_at_end: f64,
    #[serde(default = "unmeasured", deserialize_with = "nullable")]
    pub continue_elsewhere: f64,
    /// Mean |r̂_t − r_t| of the reward head on the driven episodes.
    #[serde(default = "unmeasured", deserialize_with = "nullable")]
    pub reward_error: f64,
    pub state_mae: StateMae,
    #[serde(deserialize_with = "nullable")]
    pub param_rel_err: f64,
    #[serde(deserialize_with = "nullable")]
    pub param_log_mse: f64,
    #[serde(deserialize_with = "nullable")]
    pub param_consistency: f64,
    /// Per parameter: relative error, and [mean, std] over episodes of θ* and of θ̂.
    #[serde(default)]
    pub param_rel_err_per_param: BTreeMap<String, f64>,
    #[serde(default)]
    pub param_truth: BTreeMap<String, [f64; 2]>,
    #[serde(default)]
    pub param_predicted: BTreeMap<String, [f64; 2]>,
    /// Ego-state MAE at H5 per component, in SI units.
    #[serde(default)]
    pub state_mae_h5_per_component: BTreeMap<String, f64>,
    /// The collision rate split by where the other vehicle was (`sim::clearance::CollisionSide`:
    /// front, side, rear); the three add up to `collision`.
    #[serde(default)]
    pub collision_sides: BTreeMap<String, f64>,
    /// The ego's mean speed (m/s) at its collisions.
    #[serde(default = "unmeasured", deserialize_with = "nullable")]
    pub collision_speed: f64,
}

impl ConditionMetrics {
    /// A condition's metrics before measuring: the figures a condition cannot measure (no
    /// episode long enough for the world-model sequences, no ego-dynamics module for `storm`,
    /// no world model at all for a model-free baseline) stay NaN, null in eval.json.
    pub fn unmeasured(episodes: usize) -> Self {
        let nan = f64::NAN;
        ConditionMetrics {
            episodes,
            psnr: nan,
            bev_mae: nan,
            kl: nan,
            continue_at_end: nan,
            continue_elsewhere: nan,
            reward_error: nan,
            state_mae: StateMae {
                h1: nan,
                h3: nan,
                h5: nan,
            },
            param_rel_err: nan,
            param_log_mse: nan,
            param_consistency: nan,
            collision_speed: nan,
            ..Default::default()
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalReport {
    pub variant: String,
    pub scenario: String,
    pub env_steps: usize,
    pub seed: u64,
    pub conditions: BTreeMap<String, ConditionMetrics>,
}

/// One evaluation episode step by step (the first episode of each condition), for the report's
/// θ̂ traces and tracking figures (`eval_traces.json`).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct EpisodeTrace {
    pub vehicle: String,
    pub end: String,
    /// θ̂_t (empty where no ego-dynamics module identifies) and θ*.
    pub theta_hat: Vec<[f32; 7]>,
    pub theta_true: [f32; 7],
    /// Signed lateral deviation (m) and heading error (rad) after each step.
    pub lateral_deviation: Vec<f64>,
    pub heading_error: Vec<f64>,
    /// a_t = [acc, steer].
    pub actions: Vec<[f32; 2]>,
}
