//! The actor-critic: λ-returns against a hand-computed example, the percentile normaliser, the
//! bounded normal against closed forms, and learning on a one-step bandit.

use candle_core::{Device, Tensor};
use dynadreamer_core::agent::actor::{standard_normal, ActionDist, Actor};
use dynadreamer_core::agent::returns::{lambda_returns, quantile, ReturnNormaliser};
use dynadreamer_core::agent::{Agent, AgentConfig, Rollout};
use dynadreamer_core::nn::Params;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Seeded standard-normal features (candle's own CPU generator is not seeded).
fn normal(shape: (usize, usize), seed: u64) -> Tensor {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let v: Vec<f32> = (0..shape.0 * shape.1)
        .map(|_| standard_normal(&mut rng) as f32)
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn close(a: f32, b: f32, tol: f32) -> bool {
    (a - b).abs() <= tol
}

#[test]
fn lambda_return_matches_a_hand_computed_example_with_a_termination() {
    // r = (1, 2, 3), n = (1, 0, 1), V(s_1..s_3) = (10, 20, 30), γ = λ = 0.5:
    // G_3 = 30; G_2 = 3 + 0.5·(0.5·30 + 0.5·30) = 18; G_1 = 2 (terminated); G_0 = 1 + 0.5·(0.5·10 + 0.5·2) = 4.
    let rewards = vec![vec![1.0], vec![2.0], vec![3.0]];
    let continues = vec![vec![1.0], vec![0.0], vec![1.0]];
    let values = vec![vec![99.0], vec![10.0], vec![20.0], vec![30.0]];
    let g = lambda_returns(&rewards, &continues, &values, 0.5, 0.5);
    assert_eq!(g, vec![vec![4.0], vec![2.0], vec![18.0]]);
    // λ = 0 is one-step TD, λ = 1 the discounted sum bootstrapped at the end.
    let td = lambda_returns(&rewards, &continues, &values, 0.5, 0.0);
    assert_eq!(
        td,
        vec![vec![1.0 + 0.5 * 10.0], vec![2.0], vec![3.0 + 0.5 * 30.0]]
    );
    let mc = lambda_returns(&rewards, &continues, &values, 0.5, 1.0);
    assert_eq!(
        mc,
        vec![vec![1.0 + 0.5 * 2.0], vec![2.0], vec![3.0 + 0.5 * 30.0]]
    );
}

#[test]
fn quantiles_interpolate_and_the_normaliser_tracks_the_spread() {
    let v: Vec<f32> = (0..=100).map(|i| i as f32).collect();
    assert!(close(quantile(&v, 0.05), 5.0, 1e-5));
    assert!(close(quantile(&v, 0.95), 95.0, 1e-5));
    assert!(close(quantile(&[0.0, 10.0], 0.25), 2.5, 1e-6));
    let mut n = ReturnNormaliser::new(0.99);
    assert_eq!(n.scale(), 1.0);
    n.update(&v);
    assert!(close(n.scale(), 90.0, 1e-4));
    // A second batch moves each percentile 1% of the way.
    let w: Vec<f32> = v.iter().map(|x| x * 2.0).collect();
    n.update(&w);
    assert!(close(n.low.unwrap(), 0.99 * 5.0 + 0.01 * 10.0, 1e-4));
    assert!(close(n.high.unwrap(), 0.99 * 95.0 + 0.01 * 190.0, 1e-3));
    // A spread below 1 leaves advantages unscaled.
    let mut small = ReturnNormaliser::new(0.99);
    small.update(&[0.1, 0.2, 0.3]);
    assert_eq!(small.scale(), 1.0);
}

#[test]
fn bounded_normal_log_prob_entropy_and_samples_match_closed_forms() {
    let dev = Device::Cpu;
    let dist = ActionDist {
        mean: Tensor::new(&[[0.2f32, -0.5]], &dev).unwrap(),
        std: Tensor::new(&[[0.3f32, 0.8]], &dev).unwrap(),
    };
    let x = Tensor::new(&[[0.5f32, 0.1]], &dev).unwrap();
    let lp = dist.log_prob(&x).unwrap().to_vec1::<f32>().unwrap()[0] as f64;
    let ln_pdf = |x: f64, m: f64, s: f64| {
        -0.5 * ((x - m) / s).powi(2) - s.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln()
    };
    let expected = ln_pdf(0.5, 0.2, 0.3) + ln_pdf(0.1, -0.5, 0.8);
    assert!((lp - expected).abs() < 1e-5, "{lp} vs {expected}");
    let h = dist.entropy().unwrap().to_vec1::<f32>().unwrap()[0] as f64;
    let e = |s: f64| 0.5 * (2.0 * std::f64::consts::PI * std::f64::consts::E * s * s).ln();
    assert!((h - (e(0.3) + e(0.8))).abs() < 1e-5);
    // Sample moments from the seeded stream.
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let draws: Vec<f64> = (0..20_000).map(|_| standard_normal(&mut rng)).collect();
    let mean = draws.iter().sum::<f64>() / draws.len() as f64;
    let var = draws.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / draws.len() as f64;
    assert!(
        mean.abs() < 0.02 && (var - 1.0).abs() < 0.03,
        "{mean} {var}"
    );
}

#[test]
fn actor_means_and_deviations_stay_in_their_bounds() {
    let params = Params::seeded(5, &Device::Cpu);
    let actor = Actor::new(&params, 4, 16, 1, 2, (0.1, 1.0)).unwrap();
    let features = (normal((256, 4), 1) * 1e3).unwrap();
    let d = actor.dist(&features).unwrap();
    let mean = d.mean.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let std = d.std.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(mean.iter().all(|m| (-1.0..=1.0).contains(m)));
    assert!(std.iter().all(|s| (0.1 - 1e-6..=1.0 + 1e-6).contains(s)));
}

/// A one-step bandit: reward −(a₀ − 0.5)² − (a₁ + 0.3)², episodes end after the action, so
/// G = r. REINFORCE moves the mean action towards (0.5, −0.3) and the critic learns E[r].
#[test]
fn agent_learns_a_one_step_bandit() {
    let dev = Device::Cpu;
    let config = AgentConfig {
        learning_rate: 3e-3,
        ..AgentConfig::smoke()
    };
    let features_dim = 6;
    let mut agent = Agent::new(Params::seeded(7, &dev), config, features_dim).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let batch = 64;
    let features = normal((batch, features_dim), 2);
    let target = [0.5f32, -0.3];
    let distance = |agent: &Agent, rng: &mut ChaCha8Rng| {
        let a = agent
            .actor()
            .act(&features, rng, false)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        a.iter()
            .map(|a| ((a[0] - target[0]).powi(2) + (a[1] - target[1]).powi(2)).sqrt())
            .sum::<f32>()
            / batch as f32
    };
    let before = distance(&agent, &mut rng);
    let mut last = None;
    for _ in 0..400 {
        let sample = agent.actor().act(&features, &mut rng, true).unwrap();
        // `act` clips; the bandit scores the clipped action, REINFORCE the same sample.
        let a = sample.to_vec2::<f32>().unwrap();
        let r: Vec<f32> = a
            .iter()
            .map(|a| -(a[0] - target[0]).powi(2) - (a[1] - target[1]).powi(2))
            .collect();
        let rollout = Rollout {
            features: vec![features.clone(), features.clone()],
            samples: vec![sample],
            rewards: vec![Tensor::from_vec(r, batch, &dev).unwrap()],
            continues: vec![Tensor::zeros(batch, candle_core::DType::F32, &dev).unwrap()],
            alive: vec![Tensor::ones(batch, candle_core::DType::F32, &dev).unwrap()],
        };
        last = Some(agent.update(&rollout).unwrap());
    }
    let after = distance(&agent, &mut rng);
    eprintln!("bandit: mean action distance {before} → {after}, last update {last:?}");
    assert!(
        after < 0.15 && after < 0.5 * before,
        "mean action distance {before} → {after}"
    );
    let l = last.unwrap();
    // E[r] under the final policy is about −(σ₀² + σ₁² + bias²): the critic follows it.
    assert!(
        l.value_mean < 0.0 && l.value_mean > -0.6,
        "value {}",
        l.value_mean
    );
    assert!((l.value_mean - l.return_mean).abs() < 0.15, "{l:?}");
    assert_eq!(agent.updates, 400);
}

#[test]
fn slow_critic_starts_equal_and_follows_by_the_ema_rate() {
    let dev = Device::Cpu;
    let config = AgentConfig::smoke();
    let mut agent = Agent::new(Params::seeded(9, &dev), config, 4).unwrap();
    let name = "critic.l0.weight";
    let get = |agent: &Agent, n: &str| {
        agent.params.vars()[n]
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    assert_eq!(get(&agent, name), get(&agent, &format!("slow_{name}")));
    let slow_before = get(&agent, &format!("slow_{name}"));
    let batch = 8;
    let f = normal((batch, 4), 3);
    let rollout = Rollout {
        features: vec![f.clone(), f.clone()],
        samples: vec![Tensor::zeros((batch, 2), candle_core::DType::F32, &dev).unwrap()],
        rewards: vec![Tensor::ones(batch, candle_core::DType::F32, &dev).unwrap()],
        continues: vec![Tensor::ones(batch, candle_core::DType::F32, &dev).unwrap()],
        alive: vec![Tensor::ones(batch, candle_core::DType::F32, &dev).unwrap()],
    };
    agent.update(&rollout).unwrap();
    let (fast, slow) = (get(&agent, name), get(&agent, &format!("slow_{name}")));
    for i in 0..fast.len() {
        let expected = 0.98 * slow_before[i] + 0.02 * fast[i];
        assert!(
            close(slow[i], expected, 1e-6),
            "{i}: {} vs {expected}",
            slow[i]
        );
    }
    // A rollout whose features do not cover s_H is refused.
    let bad = Rollout {
        features: vec![f.clone()],
        ..rollout
    };
    assert!(agent.update(&bad).is_err());
}

#[test]
fn continuation_weights_are_the_running_product_of_gamma_and_c_hat() {
    use dynadreamer_core::agent::continuation_weights;
    // Two rollouts, ĉ = (0.5, 0.8, 1) and (1, 0, 1), γ = 0.9: w = 1, γ·ĉ_0, γ²·ĉ_0·ĉ_1.
    let continues = vec![vec![0.5, 1.0], vec![0.8, 0.0], vec![1.0, 1.0]];
    let w = continuation_weights(&continues, 0.9);
    let expected = [1.0, 1.0, 0.45, 0.9, 0.324, 0.0];
    assert_eq!(w.len(), expected.len());
    for (a, b) in w.iter().zip(expected) {
        assert!(close(*a, b, 1e-6), "{w:?}");
    }
    assert!(continuation_weights(&[], 0.9).is_empty());
}

/// With hard 0/1 continuations and γ = 1 the running product is the alive mask, so both
/// weightings give the same update to the last bit; with a soft ĉ they differ.
#[test]
fn continuation_weighting_equals_the_alive_mask_on_hard_terminations() {
    use dynadreamer_core::agent::ImaginationWeights;
    let dev = Device::Cpu;
    let (batch, horizon, inputs) = (6, 3, 4);
    let features: Vec<Tensor> = (0..=horizon)
        .map(|t| normal((batch, inputs), 20 + t as u64))
        .collect();
    let samples: Vec<Tensor> = (0..horizon)
        .map(|t| normal((batch, 2), 40 + t as u64))
        .collect();
    let rewards: Vec<Tensor> = (0..horizon)
        .map(|t| Tensor::from_vec(vec![1.0 + t as f32; batch], batch, &dev).unwrap())
        .collect();
    // Rollout b terminates after step b % 3 for b < 3 and never for b ≥ 3.
    let hard: Vec<Vec<f32>> = (0..horizon)
        .map(|t| {
            (0..batch)
                .map(|b| if b < 3 && t == b { 0.0 } else { 1.0 })
                .collect()
        })
        .collect();
    let alive: Vec<Vec<f32>> = (0..horizon)
        .map(|t| {
            (0..batch)
                .map(|b| if b < 3 && t > b { 0.0 } else { 1.0 })
                .collect()
        })
        .collect();
    let tensors = |v: &[Vec<f32>]| -> Vec<Tensor> {
        v.iter()
            .map(|r| Tensor::from_vec(r.clone(), batch, &dev).unwrap())
            .collect()
    };
    let rollout = |continues: &[Vec<f32>]| Rollout {
        features: features.clone(),
        samples: samples.clone(),
        rewards: rewards.clone(),
        continues: tensors(continues),
        alive: tensors(&alive),
    };
    let run = |weights: ImaginationWeights, continues: &[Vec<f32>]| {
        let config = AgentConfig {
            gamma: 1.0,
            imagination_weights: weights,
            ..AgentConfig::smoke()
        };
        let mut agent = Agent::new(Params::seeded(3, &dev), config, inputs).unwrap();
        let l = agent.update(&rollout(continues)).unwrap();
        (l.actor, l.critic, l.entropy)
    };
    let by_alive = run(ImaginationWeights::Alive, &hard);
    assert_eq!(run(ImaginationWeights::Continuation, &hard), by_alive);
    let soft: Vec<Vec<f32>> = hard
        .iter()
        .map(|r| {
            r.iter()
                .map(|c| if *c == 0.0 { 0.3 } else { 0.9 })
                .collect()
        })
        .collect();
    assert_ne!(
        run(ImaginationWeights::Continuation, &soft),
        run(ImaginationWeights::Alive, &soft)
    );
}

/// Behaviour cloning: actor steps on −log π(a_expert | s) alone fit the expert's actions, leave
/// the critic alone, and a zero-weight cloning term leaves an actor-critic update unchanged.
#[test]
fn behaviour_cloning_fits_the_expert_and_weight_zero_changes_nothing() {
    use dynadreamer_core::agent::Demonstrations;
    let dev = Device::Cpu;
    let (rows, inputs) = (64, 4);
    let features = normal((rows, inputs), 70);
    // The expert's actions: a smooth function of the state inside (−1, 1).
    let targets = features
        .narrow(1, 0, 2)
        .unwrap()
        .affine(0.4, 0.1)
        .unwrap()
        .tanh()
        .unwrap();
    let config = AgentConfig {
        hidden: 64,
        ..AgentConfig::smoke()
    };
    let mut agent = Agent::new(Params::seeded(5, &dev), config.clone(), inputs).unwrap();
    let critic_before = agent.value(&features).unwrap().to_vec1::<f32>().unwrap();
    let demos = Demonstrations {
        features: &features,
        actions: &targets,
        weight: 1.0,
    };
    let first = agent.clone_step(&demos).unwrap();
    let mut last = first;
    for _ in 0..300 {
        last = agent.clone_step(&demos).unwrap();
    }
    let mean = agent.actor().dist(&features).unwrap().mean;
    let error = (mean - &targets)
        .unwrap()
        .sqr()
        .unwrap()
        .mean_all()
        .unwrap()
        .sqrt()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(
        last < first - 1.0 && error < 0.05,
        "cloning loss {first} -> {last}, action RMSE {error}"
    );
    assert_eq!(
        agent.value(&features).unwrap().to_vec1::<f32>().unwrap(),
        critic_before,
        "cloning steps move the actor only"
    );

    let horizon = 3;
    let rollout = Rollout {
        features: (0..=horizon).map(|t| normal((6, inputs), 80 + t)).collect(),
        samples: (0..horizon).map(|t| normal((6, 2), 90 + t)).collect(),
        rewards: (0..horizon)
            .map(|_| Tensor::ones(6, candle_core::DType::F32, &dev).unwrap())
            .collect(),
        continues: (0..horizon)
            .map(|_| Tensor::ones(6, candle_core::DType::F32, &dev).unwrap())
            .collect(),
        alive: (0..horizon)
            .map(|_| Tensor::ones(6, candle_core::DType::F32, &dev).unwrap())
            .collect(),
    };
    let fresh = || Agent::new(Params::seeded(6, &dev), config.clone(), inputs).unwrap();
    let (mut plain, mut zero, mut cloned) = (fresh(), fresh(), fresh());
    let plain_losses = plain.update(&rollout).unwrap();
    let zero_losses = zero
        .update_with(
            &rollout,
            Some(&Demonstrations {
                weight: 0.0,
                ..demos
            }),
        )
        .unwrap();
    let cloned_losses = cloned.update_with(&rollout, Some(&demos)).unwrap();
    let actor_of = |a: &Agent| {
        a.actor()
            .dist(&features)
            .unwrap()
            .mean
            .to_vec2::<f32>()
            .unwrap()
    };
    assert_eq!(
        actor_of(&zero),
        actor_of(&plain),
        "weight 0: the same update"
    );
    assert_eq!(zero_losses.critic, plain_losses.critic);
    assert_ne!(actor_of(&cloned), actor_of(&plain));
    assert!(cloned_losses.behaviour_cloning.is_some() && plain_losses.behaviour_cloning.is_none());
}

mod perfect_model {
    use super::*;
    use dynadreamer_core::agent::actor::clip_action;
    use dynadreamer_core::agent::perfect::{
        privileged_features, route_curvature, PerfectModel, PerfectModelConfig, FEATURES,
    };
    use dynadreamer_core::sim::env::{DrivingEnv, ResetOptions};

    fn smoke() -> PerfectModel {
        PerfectModel::new(PerfectModelConfig::smoke(), AgentConfig::smoke()).unwrap()
    }

    /// A rollout on the simulator is the simulator: replaying its clipped samples from the
    /// same snapshots gives its rewards and terminations exactly, and after a termination a
    /// row keeps its features and has zero reward, continuation and weight.
    #[test]
    fn rollouts_replay_the_simulator_exactly() {
        let mut model = smoke();
        while model.replay().len() < 200 {
            model.advance().unwrap();
        }
        let starts: Vec<_> = model.replay().iter().step_by(7).take(24).cloned().collect();
        let rollout = model.imagine(&starts).unwrap();
        let h = rollout.samples.len();
        assert_eq!(rollout.features.len(), h + 1);
        let mut env = DrivingEnv::new(model.env_config().clone()).unwrap();
        let mut terminated = 0;
        for (b, start) in starts.iter().enumerate() {
            env.restore(start.clone());
            let mut done = false;
            for t in 0..h {
                let row = |v: &Tensor| v.to_vec1::<f32>().unwrap()[b];
                let features = rollout.features[t].to_vec2::<f32>().unwrap()[b].clone();
                if done {
                    assert_eq!(row(&rollout.alive[t]), 0.0);
                    assert_eq!(row(&rollout.rewards[t]), 0.0);
                    assert_eq!(row(&rollout.continues[t]), 0.0);
                    continue;
                }
                assert_eq!(row(&rollout.alive[t]), 1.0);
                assert_eq!(features, privileged_features(&env).unwrap().to_vec());
                let a = clip_action(&rollout.samples[t])
                    .unwrap()
                    .to_vec2::<f32>()
                    .unwrap()[b]
                    .clone();
                let step = env.step([a[0] as f64, a[1] as f64]).unwrap();
                assert_eq!(
                    row(&rollout.rewards[t]),
                    step.reward as f32,
                    "row {b}, step {t}"
                );
                assert_eq!(
                    row(&rollout.continues[t]),
                    if step.terminated { 0.0 } else { 1.0 }
                );
                if step.terminated {
                    done = true;
                    terminated += 1;
                    let frozen = privileged_features(&env).unwrap().to_vec();
                    for later in &rollout.features[t + 1..] {
                        assert_eq!(later.to_vec2::<f32>().unwrap()[b], frozen);
                    }
                }
            }
        }
        // The untrained actor's wide steering leaves the lane within a few rollouts.
        assert!(terminated > 0, "no rollout terminated");
    }

    #[test]
    fn features_read_the_route_and_the_chassis() {
        let model = smoke();
        let mut env = DrivingEnv::new(model.env_config().clone()).unwrap();
        env.reset(3, &ResetOptions::default()).unwrap();
        let f = privileged_features(&env).unwrap();
        assert_eq!(f.len(), FEATURES);
        // At the spawn the ego sits on the route, heading along it, at 0.8 × its speed cap.
        assert!(f[0].abs() < 1e-3 && f[1].abs() < 1e-3, "{f:?}");
        assert!(f[2] > 0.3 && f[2] <= 0.81, "{f:?}");
        let world = env.world().unwrap();
        for (k, d) in [10.0, 20.0, 30.0].into_iter().enumerate() {
            assert_eq!(f[4 + k], (10.0 * route_curvature(world, 0, d)) as f32);
        }
        // Past the route's end the curvature reads 0.
        let last = world.route.waypoints.len();
        assert_eq!(route_curvature(world, last, 10.0), 0.0);
    }

    #[test]
    fn same_seed_same_updates() {
        let losses = || {
            let mut model = smoke();
            (0..5)
                .map(|_| {
                    let l = model.advance().unwrap().unwrap();
                    (l.losses.actor, l.losses.critic, l.recent_return)
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(losses(), losses());
    }

    /// The smoke-sized diagnostic: the return of the training episodes rises.
    #[test]
    fn smoke_training_raises_the_return() {
        let mut model = smoke();
        let mut first = None;
        let mut last = None;
        while let Some(log) = model.advance().unwrap() {
            if first.is_none() && log.episodes >= 20 {
                first = Some((log.recent_return, log.recent_length));
            }
            last = Some((log.recent_return, log.recent_length));
        }
        let (first, last) = (first.unwrap(), last.unwrap());
        eprintln!("perfect-model smoke: recent return / length {first:?} → {last:?}");
        assert!(last.0 > 1.5 * first.0, "{first:?} → {last:?}");
    }
}

/// The ridge probe of `diag probe`: it recovers a linear map exactly when the penalty is tiny,
/// shrinks towards the mean when it is large, and names ragged input.
#[test]
fn ridge_probe_recovers_a_linear_map_and_shrinks_with_its_penalty() {
    use dynadreamer_core::metrics::RidgeProbe;
    let (n, d) = (200, 3);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let x: Vec<f32> = (0..n * d)
        .map(|_| standard_normal(&mut rng) as f32 * 2.0 + 1.0)
        .collect();
    // y0 = 1 + 2·x0 − x2, y1 = −3·x1.
    let y: Vec<f32> = (0..n)
        .flat_map(|i| {
            let r = &x[i * d..(i + 1) * d];
            [1.0 + 2.0 * r[0] - r[2], -3.0 * r[1]]
        })
        .collect();
    let probe = RidgeProbe::fit(&x, &y, d, 2, 1e-9).unwrap();
    for (a, b) in probe.rmse(&x, &y).iter().zip([0.0, 0.0]) {
        assert!((a - b).abs() < 1e-4, "{a}");
    }
    let p = probe.predict(&[1.0, 2.0, 3.0]);
    assert!(
        (p[0] - 0.0).abs() < 1e-4 && (p[1] + 6.0).abs() < 1e-4,
        "{p:?}"
    );
    // A huge penalty leaves the training mean.
    let flat = RidgeProbe::fit(&x, &y, d, 2, 1e9).unwrap();
    let mean0 = (0..n).map(|i| y[i * 2] as f64).sum::<f64>() / n as f64;
    assert!((flat.predict(&[5.0, 5.0, 5.0])[0] - mean0).abs() < 1e-3);
    let err = RidgeProbe::fit(&x[..5], &y, d, 2, 1.0).unwrap_err();
    assert!(err.contains("ridge probe"), "{err}");
}
