//! Ego-dynamics encoder-decoder: zero-initialised corrections, signs and limits of the ODE,
//! agreement with the simulator, gradient flow, bounds, the online API and training (the
//! rollouts and the actuator lags: `egodyn_rollout.rs`).

#![allow(clippy::needless_range_loop)] // parallel arrays indexed together read clearer by index

use candle_core::{Device, Tensor, Var};
use dynadreamer_core::egodyn::data::{collect, Exploration};
use dynadreamer_core::egodyn::online::OnlineIdentifier;
use dynadreamer_core::egodyn::{
    theta_f32, EgoDynConfig, EgoDynamics, Normaliser, Variant, STATE_DIM, THETA_DIM,
};
use dynadreamer_core::sim::chassis::{Action, Chassis};
use dynadreamer_core::sim::env::VehicleChoice;
use dynadreamer_core::sim::fleet::{self, Theta, VehicleInstance};

mod common;
use common::*;

#[test]
fn zero_initialised_tire_is_linear_and_predictor_is_the_ode_step() {
    let m = model(Variant::Full);
    let tire = m.predictor.tire.as_ref().unwrap();
    let alpha =
        Tensor::from_slice(&[-0.2f32, -0.01, 0.0, 0.05, 0.3], (5, 1), &Device::Cpu).unwrap();
    let vx = Tensor::from_slice(&[1.0f32, 5.0, 10.0, 20.0, 30.0], (5, 1), &Device::Cpu).unwrap();
    let c = Tensor::from_slice(&[5e4f32, 1e5, 1.5e5, 2e5, 6e5], (5, 1), &Device::Cpu).unwrap();
    let force = values(&tire.force(&alpha, &vx, &c).unwrap());
    let (a, cs) = (values(&alpha), values(&c));
    for i in 0..5 {
        assert_eq!(force[i], cs[i] * a[i], "sample {i}");
    }
    let theta = row(&theta_of("Model3"));
    let psi = Tensor::randn(0f32, 1.0, (1, m.config.context), &Device::Cpu).unwrap();
    let state = row(&[12.0, 0.1, 0.5, 1.0, 0.08, 0.2]);
    let action = row(&[0.3, -0.2]);
    let window = Tensor::randn(0f32, 0.5, (1, m.config.window, 2), &Device::Cpu).unwrap();
    let recent = m.recent_actions(&window).unwrap();
    let predicted = values(&m.predict(&psi, &state, &action, &recent, &theta).unwrap());
    let ode = values(
        &m.predictor
            .physics(&state, &action, &theta, &m.config)
            .unwrap(),
    );
    assert_eq!(predicted, ode);
}

/// Why m, Iz, Cf and Cr are identified only through their combinations (the paper's
/// "dynamically equivalent combinations"): with the linear tire (the zero-initialised
/// correction), scaling all four by the same factor leaves every predicted state unchanged,
/// while changing the mass alone, and with it the combinations, does not.
#[test]
fn with_the_linear_tire_the_ode_reads_m_iz_cf_cr_only_through_their_combinations() {
    let m = model(Variant::Full);
    let state = row(&[9.0, 0.2, 0.4, 1.5, 0.12, 0.3]);
    let action = row(&[0.4, 0.35]);
    let base = theta_of("Model3");
    let step = |theta: [f32; THETA_DIM]| {
        values(
            &m.predictor
                .physics(&state, &action, &row(&theta), &m.config)
                .unwrap(),
        )
    };
    let reference = step(base);
    let mut scaled = base;
    for k in [0, 1, 4, 5] {
        scaled[k] *= 1.8;
    }
    let (c_scaled, c_base) = (Theta::combinations(&scaled), Theta::combinations(&base));
    for k in 0..4 {
        let rel = ((c_scaled[k] - c_base[k]) / c_base[k]).abs();
        assert!(rel < 1e-6, "{} moved by {rel}", Theta::COMBINATION_NAMES[k]);
    }
    for (a, b) in step(scaled).iter().zip(&reference) {
        assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "{a} vs {b}");
    }
    let mut heavier = base;
    heavier[0] *= 1.8;
    let moved = step(heavier);
    let vy_change = (moved[1] - reference[1]).abs();
    assert!(vy_change > 1e-3, "mass alone moves vy by only {vy_change}");
}

/// Steady state of the ODE under constant inputs (vx held by re-feeding the start speed).
fn steady_yaw_rate(m: &EgoDynamics, name: &str, speed: f32, steer: f32) -> (f32, f32) {
    let theta = row(&theta_of(name));
    let mut state = row(&[speed, 0.0, 0.0, 0.0, 0.0, 0.0]);
    let action = row(&[0.0, steer]);
    let mut last = Vec::new();
    for _ in 0..100 {
        let next = m
            .predictor
            .physics(&state, &action, &theta, &m.config)
            .unwrap();
        last = values(&next);
        let mut held = last.clone();
        held[0] = speed;
        state = row(&held);
    }
    (last[4], last[3])
}

#[test]
fn left_steer_gives_positive_lateral_force_and_yaw_rate() {
    let m = model(Variant::Full);
    for name in ["Model3", "Microlino", "Fusorosa"] {
        let (w, ay) = steady_yaw_rate(&m, name, 15.0, 0.1);
        assert!(w > 0.0 && ay > 0.0, "{name}: ω {w}, ay {ay}");
        let (w, ay) = steady_yaw_rate(&m, name, 15.0, -0.1);
        assert!(w < 0.0 && ay < 0.0, "{name}: ω {w}, ay {ay}");
    }
}

#[test]
fn low_speed_yaw_rate_approaches_the_kinematic_limit() {
    let m = model(Variant::Full);
    for name in ["Model3", "Microlino", "Fusorosa", "Firetruck"] {
        let th = theta_of(name);
        let (speed, steer) = (3.0f32, 0.3f32);
        let (w, _) = steady_yaw_rate(&m, name, speed, steer);
        // δ = a_steer · g(3 m/s) · δmax with g(3) = 1 − 0.05·3/8.
        let delta = steer * (1.0 - 0.05 * 3.0 / 8.0) * th[6];
        let kinematic = speed * delta.tan() / (th[2] + th[3]);
        let ratio = w / kinematic;
        // The linear model's ω = vδ/(L + K v²): a few per cent below v·δ/L at 3 m/s.
        assert!(
            (0.9..=1.02).contains(&ratio),
            "{name}: ω {w} vs v·δ/L {kinematic} ({ratio})"
        );
    }
}

/// 5-step open-loop error of the ODE with the true θ* against the simulator, from states the
/// simulator reaches under `steer` (sine of period 2 s) at `speed`.
fn ode_vs_simulator(steer: f64, speed: f64) -> f64 {
    let m = model(Variant::Full);
    let spec = fleet::vehicle("Model3").unwrap();
    let instance = VehicleInstance::nominal(&spec);
    let theta = row(&theta_f32(&instance.theta()));
    let mut chassis = Chassis::new(instance, 0.0, 0.0, 0.0, speed);
    let mut states = Vec::new();
    let mut actions = Vec::new();
    for t in 0..80 {
        let a = [
            0.15,
            steer * (std::f64::consts::TAU * t as f64 * 0.1 / 2.0).sin(),
        ];
        let ego = chassis.step(Action::new(a[0], a[1]).unwrap());
        states.push(ego.to_array().map(|x| x as f32));
        actions.push(a.map(|x| x as f32));
    }
    // Mean over origins of the lateral (vy, ω) error after 5 steps, normalised.
    let mut total = 0.0;
    let mut n = 0;
    for origin in (20..70).step_by(5) {
        let mut state = row(&states[origin]);
        for k in 0..5 {
            let action = row(&actions[origin + 1 + k]);
            state = m
                .predictor
                .physics(&state, &action, &theta, &m.config)
                .unwrap();
        }
        let p = values(&state);
        let truth = states[origin + 5];
        total += ((p[1] - truth[1]).abs() / SCALE[1] + (p[4] - truth[4]).abs() / SCALE[4]) as f64;
        n += 1;
    }
    total / n as f64
}

#[test]
fn ode_with_true_theta_tracks_the_simulator_in_the_linear_regime_and_drifts_when_saturated() {
    // Linear regime: ±0.05 steer at 15 m/s (≈ 1 m/s² lateral). Saturated: ±0.6 at 20 m/s.
    let linear = ode_vs_simulator(0.05, 15.0);
    let saturated = ode_vs_simulator(0.6, 20.0);
    eprintln!("5-step normalised |vy| + |ω| error: linear {linear:.4}, saturated {saturated:.4}");
    assert!(linear < 0.15, "linear-regime 5-step error {linear}");
    assert!(
        saturated > 10.0 * linear,
        "saturated {saturated} vs linear {linear}"
    );
}

#[test]
fn every_parameter_receives_a_gradient_once_the_zero_layers_have_moved() {
    let data = small_data();
    let lagged = EgoDynConfig {
        action_history: 4,
        actuator_lags: true,
        actuator_gains: true,
        ..EgoDynConfig::smoke()
    };
    for config in [
        EgoDynConfig::smoke(),
        EgoDynConfig::smoke().with_variant(Variant::NoOde),
        lagged,
    ] {
        let variant = config.variant;
        let mut trainer = trainer_on(&data, config);
        // Zero-initialised output layers block gradients to the layers below them until one
        // update has moved them.
        trainer.update(&data).unwrap();
        let m = &trainer.model;
        let c = &m.config;
        let batch = spaced_batch(&data, m, 7, 32, c.k_pred);
        let (losses, _) = m.losses(&batch).unwrap();
        let grads = losses.total.backward().unwrap();
        let missing = dynadreamer_core::nn::missing_gradients(&m.vars(), &grads).unwrap();
        assert!(
            missing.is_empty(),
            "{variant:?}: no gradient for {missing:?}"
        );
        if m.config.actuator_lags {
            for name in ["log_tau", "log_gain"] {
                assert!(m
                    .vars()
                    .contains_key(&format!("predictor.actuators.{name}")));
            }
        }
    }
}

#[test]
fn no_gradient_crosses_the_detached_rollout_steps() {
    let data = small_data();
    let m = model(Variant::Full);
    let c = &m.config;
    let mut batch = spaced_batch(&data, &m, 5, 8, c.k_pred);
    let origin = Var::from_tensor(&batch.origin).unwrap();
    batch.origin = origin.as_tensor().clone();
    let encoded = m
        .encode(&batch.window_states, &batch.window_actions)
        .unwrap();
    let predictions = m.rollout(&encoded, &batch, 2).unwrap();
    let first = predictions.narrow(1, 0, 1).unwrap().sum_all().unwrap();
    let second = predictions.narrow(1, 1, 1).unwrap().sum_all().unwrap();
    let magnitude = |g: Option<&Tensor>| {
        g.map_or(0.0, |g| {
            g.abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        })
    };
    let g1 = first.backward().unwrap();
    assert!(
        magnitude(g1.get(origin.as_tensor())) > 0.0,
        "step 1 depends on x_t"
    );
    // Step 2 sees x_t only through the detached step-1 prediction (the stacked output still
    // links them, with a zero gradient).
    let g2 = second.backward().unwrap();
    assert_eq!(
        magnitude(g2.get(origin.as_tensor())),
        0.0,
        "step 2 must not send gradient through the detached step-1 prediction"
    );
}

#[test]
fn parameter_head_stays_inside_its_bounds_for_any_input() {
    for iz_from_dynamic_index in [false, true] {
        let config = EgoDynConfig {
            iz_from_dynamic_index,
            ..EgoDynConfig::smoke()
        };
        let m = EgoDynamics::new(config, Normaliser::from_fleet(SCALE), &Device::Cpu).unwrap();
        let n = m.config.context;
        let (lo, hi) = m.theta_range();
        for scale in [0.0f32, 1.0, 1e3, 1e8] {
            let psi =
                (Tensor::randn(0f32, 1.0, (64, n), &Device::Cpu).unwrap() * scale as f64).unwrap();
            let theta = m
                .encoder
                .parameters(&psi, &m.norm)
                .unwrap()
                .to_vec2::<f32>()
                .unwrap();
            for t in theta {
                for k in 0..THETA_DIM {
                    assert!(
                        t[k].is_finite() && t[k] >= lo[k] * 0.9999 && t[k] <= hi[k] * 1.0001,
                        "θ̂[{k}] = {} outside [{}, {}] (dynamic index {iz_from_dynamic_index})",
                        t[k],
                        lo[k],
                        hi[k]
                    );
                }
            }
        }
        // Both zero-shot vehicles lie inside the head's range.
        for name in ["Fusorosa", "Microlino"] {
            let th = theta_of(name);
            for k in 0..THETA_DIM {
                assert!(
                    th[k] > lo[k] && th[k] < hi[k],
                    "{name} θ[{k}] outside the bounds"
                );
            }
        }
    }
}

#[test]
fn the_dynamic_index_head_gives_iz_as_k_times_m_lf_lr_with_k_inside_its_band() {
    let config = EgoDynConfig {
        iz_from_dynamic_index: true,
        ..EgoDynConfig::smoke()
    };
    let m = EgoDynamics::new(config, Normaliser::from_fleet(SCALE), &Device::Cpu).unwrap();
    let nom = m.norm.theta_nom;
    let k_nom = nom[1] / (nom[0] * nom[2] * nom[3]);
    // The fleet builds I_z = m·lf·lr, so the geometric means give k_nom = 1.
    assert!((k_nom - 1.0).abs() < 1e-4, "k_nom = {k_nom}");
    let psi =
        (Tensor::randn(0f32, 1.0, (256, m.config.context), &Device::Cpu).unwrap() * 30.0).unwrap();
    let theta = m
        .encoder
        .parameters(&psi, &m.norm)
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    let band = dynadreamer_core::egodyn::encoder::DYNAMIC_INDEX_BOUND.exp();
    let mut spread = (f32::MAX, f32::MIN);
    for t in theta {
        let k = t[1] / (t[0] * t[2] * t[3]) / k_nom;
        assert!(
            k >= 0.9999 / band && k <= band * 1.0001,
            "k = {k} outside [1/{band}, {band}]"
        );
        spread = (spread.0.min(k), spread.1.max(k));
    }
    // Large random ψ saturates the tanh both ways: k reaches both ends of its band.
    assert!(
        spread.0 < 0.75 && spread.1 > 1.35,
        "k spans only {spread:?}"
    );
}

#[test]
fn online_identifier_equals_the_batched_windows() {
    let data = small_data();
    let m = model(Variant::Full);
    let k = m.config.window;
    let ep = data.episodes[0].clone();
    let mut online = OnlineIdentifier::new();
    for t in 0..ep.len.min(40) {
        let i = ep.start + t;
        let previous = if t == 0 {
            [0.0; 2]
        } else {
            data.actions[i - 1]
        };
        let id = online.push(&m, data.states[i], previous).unwrap();
        let (mut ws, mut wa) = (Vec::new(), Vec::new());
        data.window_into(i, k, &mut ws, &mut wa);
        let states = Tensor::from_vec(ws, (1, k, STATE_DIM), &Device::Cpu).unwrap();
        let actions = Tensor::from_vec(wa, (1, k, 2), &Device::Cpu).unwrap();
        let batched = m.encode(&states, &actions).unwrap();
        let expected = values(&batched.theta_hat);
        for j in 0..THETA_DIM {
            let rel = (id.theta_hat[j] - expected[j]).abs() / expected[j].abs();
            assert!(
                rel < 1e-5,
                "step {t} θ̂[{j}]: online {} batched {}",
                id.theta_hat[j],
                expected[j]
            );
        }
    }
    assert!(online.push(&m, [f32::NAN; 6], [0.0; 2]).is_err());
}

#[test]
fn imagination_alive_mask_freezes_terminated_samples() {
    let data = small_data();
    let m = model(Variant::Full);
    let c = &m.config;
    let batch = spaced_batch(&data, &m, 3, 4, 1);
    let ctx = m
        .imagination_start(&batch.window_states, &batch.window_actions)
        .unwrap();
    let action = batch.actions.narrow(1, 0, 1).unwrap().squeeze(1).unwrap();
    let alive = Tensor::from_slice(&[1f32, 0.0, 1.0, 0.0], (4, 1), &Device::Cpu).unwrap();
    let free = m.imagine_step(&ctx, &action, None).unwrap();
    let masked = m.imagine_step(&ctx, &action, Some(&alive)).unwrap();
    let (old, new, held) = (
        ctx.psi.to_vec2::<f32>().unwrap(),
        free.psi.to_vec2::<f32>().unwrap(),
        masked.psi.to_vec2::<f32>().unwrap(),
    );
    for b in 0..4 {
        let expect = if b % 2 == 0 { &new[b] } else { &old[b] };
        assert_eq!(&held[b], expect, "sample {b}");
    }
    assert_ne!(old[0], new[0], "ψ must move for a live sample");
    // The window slid by one: its last state is the new prediction.
    let last = masked
        .states
        .narrow(1, c.window - 1, 1)
        .unwrap()
        .squeeze(1)
        .unwrap();
    assert_eq!(values(&last), values(&masked.state));
}

#[test]
fn losses_fall_on_a_small_fixed_dataset() {
    let data = small_data();
    let config = EgoDynConfig {
        updates: 300,
        learning_rate: 3e-3,
        ..EgoDynConfig::smoke()
    };
    let mut trainer = trainer_on(&data, config);
    let mut first = (0.0, 0.0);
    let mut last = (0.0, 0.0);
    for u in 0..300 {
        let l = trainer.update(&data).unwrap();
        if u < 10 {
            first.0 += l.aux / 10.0;
            first.1 += l.param / 10.0;
        }
        if u >= 290 {
            last.0 += l.aux / 10.0;
            last.1 += l.param / 10.0;
        }
    }
    eprintln!(
        "L_aux {} -> {}, L_param {} -> {}",
        first.0, last.0, first.1, last.1
    );
    // Measured with the paper's weights (α_aux 1, α_param 0.1), seed 0, 300 updates:
    // L_aux 3.28 → 0.95 (×0.29), L_param 1.82 → 1.09 (×0.60). The starting L_aux depends on
    // the data: the expert before commit "expert: brake only as hard as the stop line needs"
    // stopped at junctions at the brake limit, and its larger accelerations started the same
    // model at 8.29 (→ 1.10).
    assert!(last.0 < 0.35 * first.0, "L_aux {} -> {}", first.0, last.0);
    assert!(last.1 < 0.85 * first.1, "L_param {} -> {}", first.1, last.1);
}

#[test]
fn weights_round_trip_and_truncation_is_an_error() {
    let m = model(Variant::Full);
    let w = m.to_safetensors().unwrap();
    let loaded = EgoDynamics::from_safetensors(m.config.clone(), &w, &Device::Cpu).unwrap();
    let states = Tensor::ones(
        (2, m.config.window, STATE_DIM),
        candle_core::DType::F32,
        &Device::Cpu,
    )
    .unwrap();
    let actions = Tensor::zeros(
        (2, m.config.window, 2),
        candle_core::DType::F32,
        &Device::Cpu,
    )
    .unwrap();
    assert_eq!(
        values(&m.encode(&states, &actions).unwrap().theta_hat),
        values(&loaded.encode(&states, &actions).unwrap().theta_hat)
    );
    let err = EgoDynamics::from_safetensors(m.config.clone(), &w[..w.len() - 100], &Device::Cpu)
        .err()
        .unwrap();
    assert!(err.to_string().contains("weights"), "{err}");
    // A config that does not match the weights names the tensor.
    let bigger = EgoDynConfig {
        gru_hidden: 32,
        ..m.config.clone()
    };
    let err = EgoDynamics::from_safetensors(bigger, &w, &Device::Cpu)
        .err()
        .unwrap();
    assert!(err.to_string().contains("encoder.gru"), "{err}");
}

#[test]
fn collecting_on_two_threads_gives_the_same_dataset_as_on_one() {
    let run = |threads| {
        collect(
            &VehicleChoice::TrainPool,
            2,
            40,
            Exploration::default(),
            None,
            threads,
            |_| {},
        )
        .unwrap()
    };
    let (one, two) = (run(1), run(2));
    assert_eq!(one.episodes.len(), 2);
    assert_eq!(one, two);
}

#[test]
fn configs_the_model_cannot_build_are_refused_with_the_reason() {
    let refusals = [
        (
            EgoDynConfig {
                action_history: 9,
                ..EgoDynConfig::smoke()
            },
            "action_history 9 exceeds the window 8",
        ),
        (
            EgoDynConfig {
                actuator_lags: true,
                ..EgoDynConfig::smoke()
            },
            "actuator_lags needs action_history",
        ),
        (
            EgoDynConfig {
                action_history: 4,
                actuator_gains: true,
                ..EgoDynConfig::smoke()
            },
            "actuator_gains needs actuator_lags",
        ),
    ];
    for (config, reason) in refusals {
        let err = EgoDynamics::new(config, Normaliser::from_fleet(SCALE), &Device::Cpu)
            .err()
            .expect("refused");
        assert!(err.to_string().contains(reason), "{err}");
    }
}

#[test]
fn collection_noise_scaled_to_zero_is_the_expert_alone() {
    use dynadreamer_core::sim::env::{DrivingEnv, EnvConfig, ResetOptions, Scenario};
    use dynadreamer_core::sim::expert::Expert;
    let seed = 4;
    let logged = |noise: f64| {
        let exploration = Exploration::default().scaled(noise);
        collect(
            &VehicleChoice::TrainPool,
            1,
            seed,
            exploration,
            None,
            1,
            |_| {},
        )
        .unwrap()
    };
    let (quiet, noisy) = (logged(0.0), logged(1.0));
    // Episode 0 is urban; the expert alone replays the quiet file action for action.
    let mut env = DrivingEnv::new(EnvConfig::new(Scenario::Urban)).unwrap();
    env.reset(seed, &ResetOptions::default()).unwrap();
    let mut expert = Expert::new();
    let steps = quiet.actions.len() - 1;
    for (t, logged) in quiet.actions[..steps].iter().enumerate() {
        let a = expert.act(&mut env);
        let action = [a.acc(), a.steer()];
        assert_eq!(*logged, action.map(|x| x as f32), "step {t}");
        env.step(action).unwrap();
    }
    let differs = quiet
        .actions
        .iter()
        .zip(&noisy.actions)
        .any(|(a, b)| a != b);
    assert!(differs, "the default noise moves the actions");
}
