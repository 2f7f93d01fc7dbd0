//! Ego-dynamics encoder-decoder: zero-initialised corrections, signs and limits of the ODE,
//! agreement with the simulator, gradient flow, bounds, the online API and training.

#![allow(clippy::needless_range_loop)] // parallel arrays indexed together read clearer by index

use candle_core::{Device, Tensor, Var};
use dynadreamer_core::egodyn::data::{collect, Exploration};
use dynadreamer_core::egodyn::online::OnlineIdentifier;
use dynadreamer_core::egodyn::train::Trainer;
use dynadreamer_core::egodyn::{
    theta_f32, EgoDynConfig, EgoDynamics, Normaliser, RolloutContext, Variant, STATE_DIM, THETA_DIM,
};
use dynadreamer_core::replay::Dataset;
use dynadreamer_core::sim::chassis::{Action, Chassis};
use dynadreamer_core::sim::env::VehicleChoice;
use dynadreamer_core::sim::fleet::{self, Theta, VehicleInstance};

const SCALE: [f32; STATE_DIM] = [5.0, 0.3, 1.0, 1.5, 0.15, 0.5];

fn model(variant: Variant) -> EgoDynamics {
    let config = EgoDynConfig::smoke().with_variant(variant);
    EgoDynamics::new(config, Normaliser::from_fleet(SCALE), &Device::Cpu).unwrap()
}

fn row(values: &[f32]) -> Tensor {
    Tensor::from_slice(values, (1, values.len()), &Device::Cpu).unwrap()
}

fn theta_of(name: &str) -> [f32; THETA_DIM] {
    theta_f32(&VehicleInstance::nominal(&fleet::vehicle(name).unwrap()).theta())
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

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

fn small_data() -> Dataset {
    collect(
        &VehicleChoice::TrainPool,
        6,
        3,
        Exploration::default(),
        None,
        2,
        |_| {},
    )
    .unwrap()
}

/// A freshly initialised module for `config`, normalised on `data`, and its trainer.
fn trainer_on(data: &Dataset, config: EgoDynConfig) -> Trainer {
    let m = EgoDynamics::new(
        config,
        Normaliser::from_fleet(data.state_scale()),
        &Device::Cpu,
    )
    .unwrap();
    Trainer::new(m, data).unwrap()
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
        let idx: Vec<usize> = data.origins().into_iter().step_by(7).take(32).collect();
        let batch = data.batch(&idx, c.window, c.k_pred, m.device()).unwrap();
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
    let idx: Vec<usize> = data.origins().into_iter().step_by(5).take(8).collect();
    let mut batch = data.batch(&idx, c.window, c.k_pred, m.device()).unwrap();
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
    let idx: Vec<usize> = data.origins().into_iter().step_by(3).take(4).collect();
    let batch = data.batch(&idx, c.window, 1, m.device()).unwrap();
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
    let OneSample {
        theta,
        psi,
        action,
        window,
        state,
    } = one_sample(&config);
    let recent = m.recent_actions(&window).unwrap();
    let predict =
        |state: &Tensor, recent| values(&m.predict(&psi, state, &action, recent, &theta).unwrap());
    let base = predict(&state, &recent);
    // Other accelerations (ax, ay, ω̇) in x_t: the same prediction.
    let other_accelerations = row(&[12.0, 0.1, -2.0, 3.0, 0.08, -1.0]);
    assert_eq!(predict(&other_accelerations, &recent), base);
    // Another a_{t−1}: another prediction.
    let other_window = window
        .slice_assign(
            &[0..1, config.window - 1..config.window, 0..2],
            &Tensor::ones((1, 1, 2), candle_core::DType::F32, &Device::Cpu).unwrap(),
        )
        .unwrap();
    let moved = predict(&state, &m.recent_actions(&other_window).unwrap());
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
    let p = |s: &Tensor| {
        values(
            &reads_all
                .predict(
                    &psi,
                    s,
                    &action,
                    &reads_all.recent_actions(&window).unwrap(),
                    &theta,
                )
                .unwrap(),
        )
    };
    assert_ne!(p(&state), p(&other_accelerations));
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
    let idx: Vec<usize> = data.origins().into_iter().step_by(5).take(4).collect();
    let batch = data
        .batch(&idx, config.window, horizon, m.device())
        .unwrap();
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
    let OneSample {
        theta,
        psi,
        action,
        window,
        state,
    } = one_sample(&config);
    let fresh = m.recent_actions(&window).unwrap();
    assert_eq!(fresh.context_age, 0);
    let later = fresh.after(&action).unwrap().after(&action).unwrap();
    assert_eq!(later.context_age, 2);
    let aged = |m: &EgoDynamics, age| {
        let recent = dynadreamer_core::egodyn::RecentActions {
            context_age: age,
            ..fresh.clone()
        };
        values(&m.predict(&psi, &state, &action, &recent, &theta).unwrap())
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
    let idx: Vec<usize> = data.origins().into_iter().step_by(7).take(32).collect();
    let batch = data.batch(&idx, c.window, c.k_pred, m.device()).unwrap();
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
    let idx: Vec<usize> = data.origins().into_iter().step_by(5).take(64).collect();
    let batch = data.batch(&idx, c.window, c.k_pred, m.device()).unwrap();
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
