//! Ego-dynamics rollouts: the residual's inputs, the executed actions sliding into the recent
//! ones, the context age, the refreshed rollout and its imagination encoder, L_cons, and the
//! actuator lags.

#![allow(clippy::needless_range_loop)] // parallel arrays indexed together read clearer by index

use candle_core::{Device, Tensor};
use dynadreamer_core::egodyn::train::Trainer;
use dynadreamer_core::egodyn::{
    EgoDynConfig, EgoDynamics, Normaliser, RecentActions, RolloutContext, STATE_DIM,
};

mod common;
use common::*;

/// A smoke model whose residual's zero-initialised output layer is set to random weights, so
/// that the residual's inputs show in the prediction.
fn model_with_live_residual(config: EgoDynConfig) -> EgoDynamics {
    let m = EgoDynamics::new(config, Normaliser::from_fleet(SCALE), &Device::Cpu).unwrap();
    let vars = m.vars();
    let out = &vars["predictor.residual.l2.weight"];
    out.set(&Tensor::randn(0f32, 0.3, out.shape(), &Device::Cpu).unwrap())
        .unwrap();
    m
}

/// One Model3 sample's predictor inputs: θ, a random ψ, a_t, a random action window and x_t.
struct OneSample {
    theta: Tensor,
    psi: Tensor,
    action: Tensor,
    window: Tensor,
    state: Tensor,
}

impl OneSample {
    /// The prediction of `m` from this sample's θ, ψ and a_t, at `state` after `recent`.
    fn predict(&self, m: &EgoDynamics, state: &Tensor, recent: &RecentActions) -> Vec<f32> {
        values(
            &m.predict(&self.psi, state, &self.action, recent, &self.theta)
                .unwrap(),
        )
    }
}

fn one_sample(config: &EgoDynConfig) -> OneSample {
    OneSample {
        theta: row(&theta_of("Model3")),
        psi: Tensor::randn(0f32, 1.0, (1, config.context), &Device::Cpu).unwrap(),
        action: row(&[0.3, -0.2]),
        window: Tensor::randn(0f32, 0.5, (1, config.window, 2), &Device::Cpu).unwrap(),
        state: row(&[12.0, 0.1, 0.5, 1.0, 0.08, 0.2]),
    }
}

#[test]
fn the_residual_reads_the_recent_actions_and_with_velocities_only_not_the_accelerations() {
    let config = EgoDynConfig {
        action_history: 3,
        residual_velocities_only: true,
        ..EgoDynConfig::smoke()
    };
    let m = model_with_live_residual(config.clone());
    let s = one_sample(&config);
    let recent = m.recent_actions(&s.window).unwrap();
    let base = s.predict(&m, &s.state, &recent);
    // Other accelerations (ax, ay, ω̇) in x_t: the same prediction.
    let other_accelerations = row(&[12.0, 0.1, -2.0, 3.0, 0.08, -1.0]);
    assert_eq!(s.predict(&m, &other_accelerations, &recent), base);
    // Another a_{t−1}: another prediction.
    let other_window = s
        .window
        .slice_assign(
            &[0..1, config.window - 1..config.window, 0..2],
            &Tensor::ones((1, 1, 2), candle_core::DType::F32, &Device::Cpu).unwrap(),
        )
        .unwrap();
    let moved = s.predict(&m, &s.state, &m.recent_actions(&other_window).unwrap());
    let change: f32 = moved.iter().zip(&base).map(|(a, b)| (a - b).abs()).sum();
    assert!(
        change > 1e-4,
        "a_{{t-1}} changed the prediction by only {change}"
    );
    // Without the option the accelerations are read.
    let reads_all = model_with_live_residual(EgoDynConfig {
        residual_velocities_only: false,
        ..config
    });
    let recent_all = reads_all.recent_actions(&s.window).unwrap();
    assert_ne!(
        s.predict(&reads_all, &s.state, &recent_all),
        s.predict(&reads_all, &other_accelerations, &recent_all)
    );
}

/// A live-residual smoke model with H = 3, a batch of four origins with `horizon` next steps
/// from the small dataset, and their encoding.
fn rollout_setup(
    horizon: usize,
) -> (
    EgoDynConfig,
    EgoDynamics,
    dynadreamer_core::egodyn::loss::Batch,
    dynadreamer_core::egodyn::Encoded,
) {
    let data = small_data();
    let config = EgoDynConfig {
        action_history: 3,
        ..EgoDynConfig::smoke()
    };
    let m = model_with_live_residual(config.clone());
    let batch = spaced_batch(&data, &m, 5, 4, horizon);
    let encoded = m
        .encode(&batch.window_states, &batch.window_actions)
        .unwrap();
    (config, m, batch, encoded)
}

#[test]
fn the_rollout_slides_the_executed_actions_into_the_recent_ones() {
    let (_, m, batch, encoded) = rollout_setup(2);
    let rolled = m.rollout(&encoded, &batch, 2).unwrap();
    // Step by step: a_t joins the recent actions before a_{t+1} is applied.
    let a0 = batch.actions.narrow(1, 0, 1).unwrap().squeeze(1).unwrap();
    let a1 = batch.actions.narrow(1, 1, 1).unwrap().squeeze(1).unwrap();
    let recent = m.recent_actions(&batch.window_actions).unwrap();
    let x1 = m
        .predict(
            &encoded.psi,
            &batch.origin,
            &a0,
            &recent,
            &encoded.theta_hat,
        )
        .unwrap();
    let x2 = m
        .predict(
            &encoded.psi,
            &x1,
            &a1,
            &recent.after(&a0).unwrap(),
            &encoded.theta_hat,
        )
        .unwrap();
    assert_eq!(values(&rolled.narrow(1, 1, 1).unwrap()), values(&x2));
    // Holding the recent actions instead gives another second step.
    let held = m
        .predict(&encoded.psi, &x1, &a1, &recent, &encoded.theta_hat)
        .unwrap();
    assert_ne!(values(&held), values(&x2));
}

#[test]
fn the_residual_reads_the_context_age_only_when_told_to_and_the_rollout_counts_it() {
    let config = EgoDynConfig {
        action_history: 3,
        residual_reads_context_age: true,
        ..EgoDynConfig::smoke()
    };
    let m = model_with_live_residual(config.clone());
    let s = one_sample(&config);
    let fresh = m.recent_actions(&s.window).unwrap();
    assert_eq!(fresh.context_age, 0);
    let later = fresh.after(&s.action).unwrap().after(&s.action).unwrap();
    assert_eq!(later.context_age, 2);
    let aged = |m: &EgoDynamics, age| {
        let recent = RecentActions {
            context_age: age,
            ..fresh.clone()
        };
        s.predict(m, &s.state, &recent)
    };
    let change: f32 = aged(&m, 0)
        .iter()
        .zip(&aged(&m, 3))
        .map(|(a, b)| (a - b).abs())
        .sum();
    assert!(
        change > 1e-4,
        "the age changed the prediction by only {change}"
    );
    let ageless = model_with_live_residual(EgoDynConfig {
        residual_reads_context_age: false,
        ..config
    });
    assert_eq!(aged(&ageless, 0), aged(&ageless, 3));
}

#[test]
fn the_refreshed_rollout_shares_the_first_step_and_then_re_encodes_the_imagined_window() {
    let (config, m, batch, encoded) = rollout_setup(3);
    let fixed = m
        .rollout_with(&encoded, &batch, 3, RolloutContext::Fixed)
        .unwrap();
    let refreshed = m
        .rollout_with(&encoded, &batch, 3, RolloutContext::Refreshed)
        .unwrap();
    let step = |t: &Tensor, k| values(&t.narrow(1, k, 1).unwrap());
    assert_eq!(step(&fixed, 0), step(&refreshed, 0));
    assert_ne!(step(&fixed, 2), step(&refreshed, 2));
    // Step 2 by hand: slide the window over x̂_{t+1} and a_t, re-encode with θ̂_t, predict.
    let a0 = batch.actions.narrow(1, 0, 1).unwrap().squeeze(1).unwrap();
    let a1 = batch.actions.narrow(1, 1, 1).unwrap().squeeze(1).unwrap();
    let x1 = refreshed.narrow(1, 0, 1).unwrap();
    let k = config.window;
    let slide = |w: &Tensor, x: &Tensor| {
        Tensor::cat(&[w.narrow(1, 1, k - 1).unwrap(), x.clone()], 1).unwrap()
    };
    let states = slide(&batch.window_states, &x1);
    let actions = slide(&batch.window_actions, &a0.unsqueeze(1).unwrap());
    let again = m
        .encode_with(&states, &actions, &encoded.theta_hat)
        .unwrap();
    let x2 = m
        .predict(
            &again.psi,
            &x1.squeeze(1).unwrap(),
            &a1,
            &m.recent_actions(&actions).unwrap(),
            &again.theta_hat,
        )
        .unwrap();
    let worst = step(&refreshed, 1)
        .iter()
        .zip(values(&x2))
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(
        worst < 1e-5,
        "step 2 differs from the hand-made step by {worst}"
    );
}

fn lagged_model(history: usize) -> EgoDynamics {
    let config = EgoDynConfig {
        action_history: history,
        actuator_lags: true,
        ..EgoDynConfig::smoke()
    };
    EgoDynamics::new(config, Normaliser::from_fleet(SCALE), &Device::Cpu).unwrap()
}

#[test]
fn held_actions_pass_the_lags_unchanged_so_the_ode_is_the_papers() {
    let m = lagged_model(4);
    let theta = row(&theta_of("Model3"));
    let state = row(&[12.0, 0.1, 0.5, 1.0, 0.08, 0.2]);
    for action in [[0.3f32, -0.2], [-0.6, 0.5]] {
        let a = row(&action);
        let held = Tensor::from_slice(&action.repeat(4), (1, 4, 2), &Device::Cpu).unwrap();
        let lagged = values(
            &m.predictor
                .physics_after(&state, &a, Some(&held), &theta, &m.config)
                .unwrap(),
        );
        let instant = values(&m.predictor.physics(&state, &a, &theta, &m.config).unwrap());
        for k in 0..STATE_DIM {
            assert!(
                (lagged[k] - instant[k]).abs() <= 1e-5 * instant[k].abs().max(1.0),
                "{action:?} component {k}: {} vs {}",
                lagged[k],
                instant[k]
            );
        }
    }
}

#[test]
fn the_closed_form_actuator_state_equals_stepping_the_lag_through_the_history() {
    let history = 5;
    let m = lagged_model(history);
    let lags = m.predictor.actuators.as_ref().unwrap();
    let tau = lags.time_constants().unwrap();
    assert_eq!(tau.len(), 3);
    let recent: [[f32; 2]; 5] = [
        [0.4, -0.3],
        [-0.5, 0.1],
        [0.9, 0.6],
        [0.0, -0.8],
        [-0.2, 0.2],
    ];
    let action = [0.7f32, -0.4];
    let flat: Vec<f32> = recent.iter().flatten().copied().collect();
    let recent_t = Tensor::from_vec(flat, (1, history, 2), &Device::Cpu).unwrap();
    let substeps = m.config.substeps;
    let got = lags
        .substep_actions(&recent_t, &row(&action), substeps)
        .unwrap();
    assert_eq!(got.len(), substeps);
    // Reference: start at rest on the oldest command, then step u += (c − u)(1 − e^{−dt/τ})
    // through the history and the substeps of a_t, in f64.
    let commands = |a: [f32; 2]| [a[0].max(0.0) as f64, (-a[0]).max(0.0) as f64, a[1] as f64];
    let mut u = commands(recent[0]);
    let advance = |u: &mut [f64; 3], c: [f64; 3], dt: f64| {
        for i in 0..3 {
            u[i] = c[i] + (u[i] - c[i]) * (-dt / tau[i] as f64).exp();
        }
    };
    for a in &recent[1..] {
        advance(&mut u, commands(*a), 0.1);
    }
    for (k, effective) in got.iter().enumerate() {
        advance(&mut u, commands(action), 0.1 / substeps as f64);
        let e = values(effective);
        let want = [u[0] - u[1], u[2]];
        for i in 0..2 {
            assert!(
                (e[i] as f64 - want[i]).abs() < 1e-5,
                "substep {k} component {i}: {} vs {}",
                e[i],
                want[i]
            );
        }
    }
    // A 0.1 s time constant leaves about e^{-1} of a step change still to come after one step.
    let last = values(&got[substeps - 1]);
    assert!(
        last[1] > action[1] + 0.1 && last[1] < recent[4][1],
        "steer {}",
        last[1]
    );
}

#[test]
fn a_steer_step_after_straight_driving_turns_less_through_the_lag() {
    let m = lagged_model(4);
    let theta = row(&theta_of("Model3"));
    let state = row(&[12.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    let action = row(&[0.0, 0.3]);
    let straight = Tensor::zeros((1, 4, 2), candle_core::DType::F32, &Device::Cpu).unwrap();
    let lagged = values(
        &m.predictor
            .physics_after(&state, &action, Some(&straight), &theta, &m.config)
            .unwrap(),
    );
    let instant = values(
        &m.predictor
            .physics(&state, &action, &theta, &m.config)
            .unwrap(),
    );
    // Yaw rate (component 4): positive for a left steer, and smaller behind the lag.
    assert!(lagged[4] > 0.0, "{lagged:?}");
    assert!(
        lagged[4] < 0.8 * instant[4],
        "{} vs {}",
        lagged[4],
        instant[4]
    );
}

/// L_cons trains the encoder alone (the rollout's predictions enter Ŵ detached), needs at
/// least one imagined step, and the total counts it with α_cons.
#[test]
fn the_consistency_loss_trains_only_the_encoder_and_counts_with_its_weight() {
    let data = small_data();
    let build = |alpha_consistency: f64| {
        let config = EgoDynConfig {
            alpha_consistency,
            ..EgoDynConfig::smoke()
        };
        let mut trainer = trainer_on(&data, config);
        // Moves the zero-initialised layers, which would otherwise block gradients.
        trainer.update(&data).unwrap();
        trainer.model
    };
    let m = build(1.0);
    let c = &m.config;
    let batch = spaced_batch(&data, &m, 7, 32, c.k_pred);
    let encoded = m
        .encode(&batch.window_states, &batch.window_actions)
        .unwrap();
    let predictions = m.rollout(&encoded, &batch, c.k_pred).unwrap();
    let consistency = m
        .consistency(&batch, &predictions, &encoded.theta_hat)
        .unwrap();
    assert!(consistency.to_scalar::<f32>().unwrap() > 0.0);
    let grads = consistency.backward().unwrap();
    let missing = dynadreamer_core::nn::missing_gradients(&m.vars(), &grads).unwrap();
    for name in m.vars().keys() {
        let reached = !missing.contains(name);
        assert_eq!(
            reached,
            name.starts_with("encoder."),
            "{name}: gradient from L_cons = {reached}"
        );
    }
    let one_step = predictions.narrow(1, 0, 1).unwrap();
    let zero = m
        .consistency(&batch, &one_step, &encoded.theta_hat)
        .unwrap();
    assert_eq!(zero.to_scalar::<f32>().unwrap(), 0.0);
    for alpha in [0.0, 1.0] {
        let m = build(alpha);
        let (l, _) = m.losses(&batch).unwrap();
        let [total, aux, param, cons] = [&l.total, &l.aux, &l.param, &l.consistency]
            .map(|t| t.to_scalar::<f32>().unwrap() as f64);
        assert_eq!(
            cons > 0.0,
            alpha > 0.0,
            "L_cons = {cons} at α_cons = {alpha}"
        );
        let expected = c.alpha_aux * aux + c.alpha_param * param + alpha * cons;
        assert!(
            (total - expected).abs() < 1e-5,
            "{total} against {expected}"
        );
    }
}

/// An imagination encoder: a module built with one draws the same identifier and predictor
/// weights as without; added to a trained module it starts as a copy of the identifier (so it
/// re-encodes exactly as the shared encoder did); only the refreshed L_aux and L_cons reach it;
/// training it alone moves nothing else and lowers the refreshed rollout's error on a fixed
/// batch; imagination then re-encodes with it; and it survives a save and load.
#[test]
fn an_imagination_encoder_starts_as_the_identifier_and_trains_alone() {
    let data = small_data();
    let norm = Normaliser::from_fleet(data.state_scale());
    let with = EgoDynConfig {
        imagination_updates: 40,
        imagination_learning_rate: 1e-3,
        alpha_consistency: 1.0,
        ..EgoDynConfig::smoke()
    };
    let values = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let fresh = EgoDynamics::new(with.clone(), norm.clone(), &Device::Cpu).unwrap();
    let plain = EgoDynamics::new(EgoDynConfig::smoke(), norm.clone(), &Device::Cpu).unwrap();
    let plain_vars = plain.vars();
    let mut separate = 0;
    for (name, var) in fresh.vars() {
        match plain_vars.get(&name) {
            Some(other) => assert_eq!(
                values(var.as_tensor()),
                values(other.as_tensor()),
                "{name} starts elsewhere with an imagination encoder"
            ),
            None => {
                assert!(name.starts_with("imagination_encoder."), "{name}");
                separate += 1;
            }
        }
    }
    let encoder_vars = plain_vars.keys().filter(|n| n.starts_with("encoder."));
    assert_eq!(separate, encoder_vars.count());
    let message = Trainer::imagination_only(plain, &data)
        .err()
        .expect("nothing to train")
        .to_string();
    assert!(message.contains("imagination encoder"), "{message}");

    let mut trainer = trainer_on(&data, EgoDynConfig::smoke());
    for _ in 0..20 {
        trainer.update(&data).unwrap();
    }
    let shared = trainer.model;
    let refused = shared.with_imagination_encoder(EgoDynConfig::smoke());
    assert!(refused.is_err(), "no updates, no imagination encoder");
    let m = shared.with_imagination_encoder(with.clone()).unwrap();
    assert_eq!(m.config, with);
    let c = &m.config;
    let batch = spaced_batch(&data, &m, 5, 64, c.k_pred);
    let (states, actions) = (&batch.window_states, &batch.window_actions);
    let theta = m.encode(states, actions).unwrap().theta_hat;
    let copy = m.reencode(states, actions, &theta).unwrap();
    let original = shared.reencode(states, actions, &theta).unwrap();
    assert_eq!(values(&copy.psi), values(&original.psi));
    assert_eq!(values(&copy.theta_hat), values(&original.theta_hat));

    let reaches = |loss: &Tensor| -> Vec<String> {
        let grads = loss.backward().unwrap();
        let missing = dynadreamer_core::nn::missing_gradients(&m.vars(), &grads).unwrap();
        m.vars()
            .into_keys()
            .filter(|n| n.starts_with("imagination_encoder.") && !missing.contains(n))
            .collect()
    };
    let (refreshed, _) = m.losses_with(&batch, RolloutContext::Refreshed).unwrap();
    let (fixed, _) = m.losses_with(&batch, RolloutContext::Fixed).unwrap();
    assert_eq!(
        reaches(&refreshed.aux).len(),
        separate,
        "the refreshed L_aux"
    );
    assert_eq!(reaches(&refreshed.consistency).len(), separate, "L_cons");
    assert!(reaches(&fixed.aux).is_empty(), "the fixed L_aux reaches it");
    assert!(reaches(&refreshed.param).is_empty(), "L_param reaches it");
    let grads = refreshed.consistency.backward().unwrap();
    let missing = dynadreamer_core::nn::missing_gradients(&m.vars(), &grads).unwrap();
    for name in m.vars().keys() {
        let reached = !missing.contains(name);
        assert_eq!(
            reached,
            name.starts_with("imagination_encoder."),
            "{name}: L_cons"
        );
    }

    let refreshed_aux = |m: &EgoDynamics| {
        let (l, _) = m.losses_with(&batch, RolloutContext::Refreshed).unwrap();
        l.aux.to_scalar::<f32>().unwrap()
    };
    let start = refreshed_aux(&m);
    let mut trainer = Trainer::imagination_only(m, &data).unwrap();
    assert_eq!(trainer.planned_updates(), 40);
    for _ in 0..40 {
        trainer.update(&data).unwrap();
    }
    let m = trainer.model;
    let end = refreshed_aux(&m);
    assert!(end < 0.97 * start, "refreshed L_aux {start} -> {end}");
    let frozen = shared.vars();
    for (name, var) in m.vars() {
        match frozen.get(&name) {
            Some(old) => assert_eq!(values(old.as_tensor()), values(var.as_tensor()), "{name}"),
            None => assert!(name.starts_with("imagination_encoder."), "{name}"),
        }
    }

    // Imagination re-encodes with the imagination encoder, not the identifier.
    let ctx = m.imagination_start(states, actions).unwrap();
    let action = batch.actions.narrow(1, 0, 1).unwrap().squeeze(1).unwrap();
    let next = m.imagine_step(&ctx, &action, None).unwrap();
    let imagined = m
        .reencode(&next.states, &next.actions, &ctx.theta_hat)
        .unwrap();
    let identified = m
        .encode_with(&next.states, &next.actions, &ctx.theta_hat)
        .unwrap();
    assert_eq!(values(&next.psi), values(&imagined.psi));
    assert_ne!(values(&imagined.psi), values(&identified.psi));
    let bytes = m.to_safetensors().unwrap();
    let loaded = EgoDynamics::from_safetensors(m.config.clone(), &bytes, &Device::Cpu).unwrap();
    let reloaded = loaded
        .reencode(&next.states, &next.actions, &ctx.theta_hat)
        .unwrap();
    assert_eq!(values(&reloaded.psi), values(&imagined.psi));
}
