//! The whole world model: it overfits a fixed batch with no gradient into ψ, imagines with the
//! ego-dynamics update deterministically, trains the agent on its rollouts, masks padding out
//! of every loss, learns the privileged head without disturbing the rest, and applies the
//! imagined lane rule to ĉ.

use candle_core::{Device, Tensor};
use dynadreamer_core::nn::Params;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

mod common;
use common::*;

const STEPS: usize = 40;

fn wm_batch(
    config: &dynadreamer_core::wm::model::WmConfig,
    psi: Option<Tensor>,
) -> dynadreamer_core::wm::model::WmBatch {
    let (b, t, size) = (config.batch, config.seq_len, config.tokenizer.image);
    let images = bev_batch(size, b * t)
        .reshape((b, t, 3, size, size))
        .unwrap();
    let actions = randn(&[b, t, 2], 30);
    let rewards: Vec<f32> = (0..b * t).map(|i| (i % 5) as f32 * 0.3 - 0.2).collect();
    let mut cont = vec![1.0f32; b * t];
    cont[b * t - 1] = 0.0;
    let (frame_mask, transition_mask) =
        dynadreamer_core::wm::model::WmBatch::complete_masks(b, t, &Device::Cpu).unwrap();
    dynadreamer_core::wm::model::WmBatch {
        images,
        actions,
        rewards,
        continues: Tensor::from_vec(cont, (b, t), &Device::Cpu).unwrap(),
        frame_mask,
        transition_mask,
        psi,
        privileged: None,
    }
}

/// Privileged targets (B, T, 8) that the frames determine: each channel's mean brightness and
/// contrasts between them, so that a head on [z_t, h_{t−1}] can learn them.
fn privileged_targets(batch: &dynadreamer_core::wm::model::WmBatch) -> Tensor {
    let (b, t, _, _, _) = batch.images.dims5().unwrap();
    let means = batch.images.mean(4).unwrap().mean(3).unwrap(); // (B, T, 3)
    let v = means.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let rows: Vec<f32> = v
        .chunks(3)
        .flat_map(|m| {
            [
                m[0] - 0.5,
                m[1] - 0.5,
                m[2] - 0.5,
                m[0] - m[1],
                m[1] - m[2],
                m[2] - m[0],
                0.1 * (m[0] + m[1]),
                0.05 * m[2],
            ]
        })
        .collect();
    Tensor::from_vec(rows, (b, t, 8), &Device::Cpu).unwrap()
}

#[test]
fn smoke_world_model_overfits_a_fixed_batch_and_sends_no_gradient_into_psi() {
    use dynadreamer_core::wm::model::{WmConfig, WmVariant, WorldModel};
    for variant in [
        WmVariant::Dynadreamer,
        WmVariant::Storm,
        WmVariant::NoModulation,
    ] {
        let config = WmConfig {
            variant,
            ..WmConfig::smoke()
        };
        let params = Params::seeded(5, &Device::Cpu);
        let wm = WorldModel::new(&params, config.clone()).unwrap();
        let psi = candle_core::Var::from_tensor(&randn(
            &[config.batch, config.seq_len, config.context],
            31,
        ))
        .unwrap();
        let batch = wm_batch(&config, Some(psi.as_tensor().clone()));
        let mut opt =
            dynadreamer_core::optim::Adam::new(params.vars().into_values(), 2e-3).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let mut totals = Vec::new();
        for step in 0..STEPS {
            let l = wm.losses(&batch, &mut rng).unwrap();
            totals.push(l.total.to_scalar::<f32>().unwrap());
            let grads = l.total.backward().unwrap();
            assert!(
                grads.get(psi.as_tensor()).is_none(),
                "{variant:?}: gradient reached ψ"
            );
            if step == 1 {
                // After one update every zero-initialised layer has moved off zero.
                let missing =
                    dynadreamer_core::nn::missing_gradients(&params.vars(), &grads).unwrap();
                assert!(
                    missing.is_empty(),
                    "{variant:?}: no gradient for {missing:?}"
                );
            }
            opt.step(&grads).unwrap();
        }
        let (first, last) = (totals[0], totals[totals.len() - 1]);
        eprintln!("{variant:?}: world-model loss {first} → {last}");
        assert!(last < 0.5 * first, "{variant:?}: loss {first} → {last}");
    }
}

#[test]
fn imagination_rolls_out_with_the_ego_dynamics_update_and_is_deterministic() {
    use dynadreamer_core::egodyn::{EgoDynConfig, EgoDynamics, Normaliser};
    use dynadreamer_core::wm::model::{WmConfig, WorldModel};
    let config = WmConfig::smoke();
    let params = Params::seeded(7, &Device::Cpu);
    let wm = WorldModel::new(&params, config.clone()).unwrap();
    let ego = EgoDynamics::new(
        EgoDynConfig::smoke(),
        Normaliser::from_fleet([5.0, 0.3, 1.0, 1.5, 0.15, 0.5]),
        &Device::Cpu,
    )
    .unwrap();
    let (b, k, horizon) = (3, 4, 6);
    let frames = bev_batch(64, b * k).reshape((b, k, 3, 64, 64)).unwrap();
    let actions = randn(&[b, k, 2], 40);
    let window = ego.config.window;
    let states = randn(&[b, window, 6], 41).affine(2.0, 8.0).unwrap();
    let ego_actions = randn(&[b, window, 2], 42);
    let run = |seed: u64| {
        let mut ctx = ego.imagination_start(&states, &ego_actions).unwrap();
        let psi = ctx.psi.unsqueeze(1).unwrap().repeat((1, k, 1)).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut steps = 0;
        let mut ego_actions_seen = Vec::new();
        let out = wm
            .imagine(
                dynadreamer_core::wm::model::WarmUp {
                    context: dynadreamer_core::wm::model::ContextInput::Frames(&frames),
                    actions: &actions,
                    psi: Some(&psi),
                },
                horizon,
                &mut rng,
                |h, _z, _psi| h.narrow(1, 0, 2).unwrap().tanh(),
                |_psi, a, alive| {
                    steps += 1;
                    ego_actions_seen.push(a.to_vec2::<f32>()?);
                    ctx = ego.imagine_step(&ctx, a, Some(alive))?;
                    Ok(ctx.psi.clone())
                },
            )
            .unwrap();
        assert_eq!(steps, horizon);
        // The first imagined step's ψ comes from the ego state the context's last action
        // leads to; each later one from the imagined action before it.
        assert_eq!(
            ego_actions_seen[0],
            actions
                .narrow(1, k - 1, 1)
                .unwrap()
                .squeeze(1)
                .unwrap()
                .to_vec2::<f32>()
                .unwrap()
        );
        for (seen, action) in ego_actions_seen[1..].iter().zip(&out.actions) {
            assert_eq!(*seen, action.to_vec2::<f32>().unwrap());
        }
        out
    };
    let a = run(1);
    assert_eq!(a.hidden.len(), horizon);
    assert_eq!(a.hidden[0].dims(), [b, config.width]);
    assert_eq!(a.latents[0].dims(), [b, config.tokenizer.latent()]);
    for t in 1..horizon {
        let (prev, now) = (
            a.alive[t - 1].to_vec1::<f32>().unwrap(),
            a.alive[t].to_vec1::<f32>().unwrap(),
        );
        assert!(
            now.iter().zip(&prev).all(|(n, p)| n <= p),
            "alive never comes back"
        );
    }
    let b2 = run(1);
    for t in 0..horizon {
        assert_eq!(
            a.rewards[t].to_vec1::<f32>().unwrap(),
            b2.rewards[t].to_vec1::<f32>().unwrap()
        );
    }
}

#[test]
fn tokenizer_gemm_and_candle_kernels_give_the_same_loss_and_gradients() {
    use dynadreamer_core::nn::Kernels;
    let images = bev_batch(64, 3);
    let run = |conv: Kernels| {
        let params = Params::seeded(4, &Device::Cpu);
        params.set_kernels(conv);
        let tok = tokenizer(&params, 64, 8, 8);
        let logits = tok.encode(&images).unwrap();
        let decoded = tok.decode(&logits.flatten_from(1).unwrap()).unwrap();
        let loss = tok.reconstruction_loss(&decoded, &images).unwrap();
        let grads = loss.backward().unwrap();
        let mut out = vec![loss.to_scalar::<f32>().unwrap()];
        for (_, var) in params.vars() {
            let g = grads.get(var.as_tensor()).unwrap();
            out.push(
                g.sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
                    .sqrt(),
            );
        }
        out
    };
    let (gemm, candle) = (run(Kernels::Fast), run(Kernels::Candle));
    assert_eq!(gemm.len(), candle.len());
    for (i, (a, b)) in gemm.iter().zip(&candle).enumerate() {
        assert!(
            (a - b).abs() <= 1e-4 * b.abs().max(1e-3),
            "entry {i}: gemm {a}, candle {b}"
        );
    }
}

#[test]
fn agent_imagines_in_the_world_model_and_updates_on_the_rollout() {
    use dynadreamer_core::agent::{Agent, AgentConfig};
    use dynadreamer_core::wm::model::{WarmUp, WmConfig, WorldModel};
    let config = WmConfig {
        variant: dynadreamer_core::wm::model::WmVariant::Storm,
        ..WmConfig::smoke()
    };
    let params = Params::seeded(11, &Device::Cpu);
    let wm = WorldModel::new(&params, config.clone()).unwrap();
    let inputs = config.tokenizer.latent() + config.width;
    let mut agent = Agent::new(
        Params::seeded(12, &Device::Cpu),
        AgentConfig::smoke(),
        inputs,
    )
    .unwrap();
    let (b, k, horizon) = (2, 3, 5);
    let frames = bev_batch(64, b * k).reshape((b, k, 3, 64, 64)).unwrap();
    let actions = randn(&[b, k, 2], 50);
    let start = WarmUp {
        context: dynadreamer_core::wm::model::ContextInput::Frames(&frames),
        actions: &actions,
        psi: None,
    };
    let run = |seed: u64| {
        let (mut wm_rng, mut actor_rng) = (
            ChaCha8Rng::seed_from_u64(seed),
            ChaCha8Rng::seed_from_u64(seed + 1),
        );
        agent
            .imagine(
                &wm,
                start,
                horizon,
                &mut wm_rng,
                &mut actor_rng,
                |p, _, _| Ok(p.clone()),
            )
            .unwrap()
    };
    let rollout = run(3);
    assert_eq!(rollout.features.len(), horizon + 1);
    assert_eq!(rollout.features[horizon].dims(), [b, inputs]);
    assert_eq!(rollout.samples.len(), horizon);
    assert_eq!(rollout.samples[0].dims(), [b, 2]);
    // The same seeds give the same rollout.
    let again = run(3);
    let flat = |r: &dynadreamer_core::agent::Rollout| {
        Tensor::cat(&r.samples, 0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    assert_eq!(flat(&rollout), flat(&again));
    let losses = agent.update(&rollout).unwrap();
    assert!(
        losses.actor.is_finite() && losses.critic.is_finite(),
        "{losses:?}"
    );
    assert!(losses.critic_grad_norm > 0.0 && losses.actor_grad_norm > 0.0);
}

/// Replaces what row 0 holds from step `from` on: other frames, actions, ψ, rewards and
/// continuation flags.
fn scramble_tail(
    batch: &dynadreamer_core::wm::model::WmBatch,
    from: usize,
) -> dynadreamer_core::wm::model::WmBatch {
    let (b, t) = batch.continues.dims2().unwrap();
    let replace = |x: &Tensor, by: &Tensor| -> Tensor {
        let row = x.narrow(0, 0, 1).unwrap();
        let row = Tensor::cat(
            &[
                row.narrow(1, 0, from).unwrap(),
                by.narrow(0, 0, 1)
                    .unwrap()
                    .narrow(1, from, t - from)
                    .unwrap(),
            ],
            1,
        )
        .unwrap();
        Tensor::cat(&[row, x.narrow(0, 1, b - 1).unwrap()], 0).unwrap()
    };
    let mut rewards = batch.rewards.clone();
    for r in &mut rewards[from..t] {
        *r = 25.0;
    }
    dynadreamer_core::wm::model::WmBatch {
        images: replace(&batch.images, &batch.images.affine(-1.0, 1.0).unwrap()),
        actions: replace(&batch.actions, &batch.actions.neg().unwrap()),
        rewards,
        continues: replace(&batch.continues, &batch.continues.zeros_like().unwrap()),
        frame_mask: batch.frame_mask.clone(),
        transition_mask: batch.transition_mask.clone(),
        psi: batch.psi.as_ref().map(|p| replace(p, &p.neg().unwrap())),
        privileged: batch
            .privileged
            .as_ref()
            .map(|p| replace(p, &p.affine(-1.0, 0.3).unwrap())),
    }
}

#[test]
fn padding_after_an_episode_end_is_masked_out_of_every_world_model_loss() {
    use dynadreamer_core::wm::model::{WmConfig, WorldModel};
    let config = WmConfig {
        privileged_weight: 1.0,
        ..WmConfig::smoke()
    };
    let (b, t) = (config.batch, config.seq_len);
    let params = Params::seeded(9, &Device::Cpu);
    let wm = WorldModel::new(&params, config.clone()).unwrap();
    let psi = randn(&[b, t, config.context], 32);
    let mut batch = wm_batch(&config, Some(psi));
    batch.privileged = Some(privileged_targets(&batch));
    // A few updates first, so that no zero-initialised head reads the same for any target.
    let mut opt = dynadreamer_core::optim::Adam::new(params.vars().into_values(), 1e-2).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for _ in 0..3 {
        let l = wm.losses(&batch, &mut rng).unwrap();
        opt.step(&l.total.backward().unwrap()).unwrap();
    }
    // Row 0's episode ends at step 4: frames 0..=4 are real, transitions 0..4.
    let last = 4;
    let mask = |upto: usize| -> Tensor {
        let v: Vec<f32> = (0..b * t)
            .map(|i| f32::from(u8::from(i >= t || i < upto)))
            .collect();
        Tensor::from_vec(v, (b, t), &Device::Cpu).unwrap()
    };
    batch.frame_mask = mask(last + 1);
    batch.transition_mask = mask(last);
    let losses = |batch: &dynadreamer_core::wm::model::WmBatch| -> Vec<f32> {
        let l = wm.losses(batch, &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
        [
            &l.reconstruction,
            &l.reward,
            &l.continuation,
            &l.dynamics,
            &l.representation,
            &l.kl,
            &l.privileged,
        ]
        .iter()
        .map(|x| x.to_scalar::<f32>().unwrap())
        .collect()
    };
    let masked = losses(&batch);
    // The frames after the last observation and the transition out of it do not count.
    // Nor does what the token of the last observation carries beyond its frame: its action,
    // ψ, reward and continuation flag.
    let mut scrambled = scramble_tail(&batch, last + 1);
    scrambled.rewards[last] = -40.0;
    let last_step = |x: &Tensor, by: f64| -> Tensor {
        let mut v = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let width = v.len() / (b * t);
        for w in &mut v[last * width..(last + 1) * width] {
            *w = by as f32 - *w;
        }
        Tensor::from_vec(v, x.dims(), &Device::Cpu).unwrap()
    };
    scrambled.actions = last_step(&scrambled.actions, 0.3);
    scrambled.continues = last_step(&scrambled.continues, 1.0);
    scrambled.psi = scrambled.psi.as_ref().map(|p| last_step(p, 0.7));
    let after = losses(&scrambled);
    for (name, (x, y)) in [
        "reconstruction",
        "reward",
        "continuation",
        "dynamics",
        "rep",
        "kl",
        "privileged",
    ]
    .iter()
    .zip(masked.iter().zip(&after))
    {
        assert!(
            (x - y).abs() <= 1e-5 * x.abs().max(1.0),
            "{name}: {x} vs {y}"
        );
    }
    // Without the masks the same change moves every loss.
    let (frames, transitions) =
        dynadreamer_core::wm::model::WmBatch::complete_masks(b, t, &Device::Cpu).unwrap();
    let complete = |mut batch: dynadreamer_core::wm::model::WmBatch| {
        batch.frame_mask = frames.clone();
        batch.transition_mask = transitions.clone();
        losses(&batch)
    };
    let before = complete(batch.clone());
    let changed = complete(scrambled);
    // (The free-bits-clipped dynamics and representation terms of a fresh model sit at their
    // floor either way; the raw KL shows the prior's change.)
    for (i, name) in [
        (0, "reconstruction"),
        (1, "reward"),
        (2, "continuation"),
        (5, "kl"),
        (6, "privileged"),
    ] {
        let (x, y) = (before[i], changed[i]);
        assert!(
            (x - y).abs() > 1e-4 * x.abs().max(1.0),
            "{name}: {x} vs {y}"
        );
    }
}

#[test]
fn privileged_head_learns_its_targets_and_leaves_the_rest_of_the_model_as_it_was() {
    use dynadreamer_core::wm::model::{WmConfig, WorldModel};
    let plain = WmConfig::smoke();
    let config = WmConfig {
        privileged_weight: 1.0,
        ..plain.clone()
    };
    let (b, t) = (config.batch, config.seq_len);
    let mut batch = wm_batch(&config, Some(randn(&[b, t, config.context], 33)));
    batch.privileged = Some(privileged_targets(&batch));
    // The head is made last: every other parameter starts as it would without it, so the
    // paper's losses come out the same, and the head's own term is the only addition.
    let with_head = WorldModel::new(&Params::seeded(4, &Device::Cpu), config.clone()).unwrap();
    let without = WorldModel::new(&Params::seeded(4, &Device::Cpu), plain).unwrap();
    let a = with_head
        .losses(&batch, &mut ChaCha8Rng::seed_from_u64(5))
        .unwrap();
    let c = without
        .losses(&batch, &mut ChaCha8Rng::seed_from_u64(5))
        .unwrap();
    let scalar = |x: &Tensor| x.to_scalar::<f32>().unwrap();
    for (name, x, y) in [
        ("reconstruction", &a.reconstruction, &c.reconstruction),
        ("reward", &a.reward, &c.reward),
        ("continuation", &a.continuation, &c.continuation),
        ("kl", &a.kl, &c.kl),
    ] {
        assert_eq!(scalar(x), scalar(y), "{name}");
    }
    assert_eq!(scalar(&c.privileged), 0.0);
    let extra = scalar(&a.total) - scalar(&c.total);
    assert!(
        (extra - scalar(&a.privileged)).abs() <= 1e-4 * extra.abs().max(1.0),
        "total grows by {extra}, the privileged term is {}",
        scalar(&a.privileged)
    );
    // A batch without targets is refused, naming the setting that needs them.
    let mut unlabelled = batch.clone();
    unlabelled.privileged = None;
    let err = with_head
        .losses(&unlabelled, &mut ChaCha8Rng::seed_from_u64(5))
        .err()
        .expect("no targets")
        .to_string();
    assert!(err.contains("privileged_weight"), "{err}");
    // Training on the batch fits the targets.
    let params = Params::seeded(6, &Device::Cpu);
    let wm = WorldModel::new(&params, config.clone()).unwrap();
    let mut opt = dynadreamer_core::optim::Adam::new(params.vars().into_values(), 3e-3).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut first = None;
    let mut last = 0.0;
    for _ in 0..STEPS {
        let l = wm.losses(&batch, &mut rng).unwrap();
        last = scalar(&l.privileged);
        first.get_or_insert(last);
        opt.step(&l.total.backward().unwrap()).unwrap();
    }
    let first = first.unwrap();
    eprintln!("privileged {first} → {last}");
    assert!(last < 0.3 * first, "privileged {first} → {last}");
    // The head reads the actor's input [z_t, h_{t−1}].
    let (latent, width) = (config.tokenizer.latent(), config.width);
    let z = randn(&[3, latent], 8);
    let h = randn(&[3, width], 9);
    let features = Tensor::cat(&[&z, &h], 1).unwrap();
    let read = wm.privileged(&features).expect("has a head").unwrap();
    assert_eq!(read.dims(), &[3, 8]);
    // Without `actor_reads_privileged` the actor reads [z, h]; with it, the head's reading in
    // units of its precision follows.
    assert_eq!(
        max_abs_diff(&wm.actor_features(&z, &h, None).unwrap(), &features),
        0.0
    );
    assert_eq!(config.actor_inputs(), latent + width);
    let reading = WmConfig {
        actor_reads_privileged: true,
        ..config.clone()
    };
    let reader = WorldModel::new(&params, reading.clone()).unwrap();
    let extended = reader.actor_features(&z, &h, None).unwrap();
    assert_eq!(extended.dims(), &[3, reading.actor_inputs()]);
    assert_eq!(reading.actor_inputs(), latent + width + 8);
    let precision =
        Tensor::new(&dynadreamer_core::sim::privileged::PRECISION, &Device::Cpu).unwrap();
    let expected = reader
        .privileged(&features)
        .unwrap()
        .unwrap()
        .broadcast_div(&precision)
        .unwrap();
    assert!(max_abs_diff(&extended.narrow(1, latent + width, 8).unwrap(), &expected) < 1e-6);
    assert_eq!(
        max_abs_diff(&extended.narrow(1, 0, latent + width).unwrap(), &features),
        0.0
    );
    // Reading a head that is not there is refused, naming both settings.
    let err = WorldModel::new(
        &Params::seeded(1, &Device::Cpu),
        WmConfig {
            actor_reads_privileged: true,
            ..WmConfig::smoke()
        },
    )
    .err()
    .expect("no head")
    .to_string();
    assert!(
        err.contains("actor_reads_privileged") && err.contains("privileged_weight"),
        "{err}"
    );
}

/// Imagines the same rollout with a model of config `plain` and one of config `ruled` (one
/// store, so the same weights) and checks that each imagined step's continuation under `ruled`
/// is the plain ĉ where `keep` holds for the privileged head's reading of the state the action
/// leads into, [z_{t+1}, h_t], and 0 elsewhere; every latent, reward and hidden state is drawn
/// as without the rules. Both outcomes must occur.
fn check_imagined_rule(
    plain: dynadreamer_core::wm::model::WmConfig,
    ruled: dynadreamer_core::wm::model::WmConfig,
    keep: impl Fn(&[f32]) -> bool,
) {
    use dynadreamer_core::wm::model::{ContextInput, WarmUp, WorldModel};
    let params = Params::seeded(11, &Device::Cpu);
    let free = WorldModel::new(&params, plain.clone()).unwrap();
    let ruled_model = WorldModel::new(&params, ruled).unwrap();
    // An untrained head's last layer starts at zero (every reading 0): random weights spread
    // its readings across the limits.
    let last = &params.vars()["privileged_head.l1.weight"];
    last.set(&randn(last.dims(), 51).affine(2.0, 0.0).unwrap())
        .unwrap();
    let (b, k, horizon) = (4, 4, 6);
    let frames = bev_batch(64, b * k).reshape((b, k, 3, 64, 64)).unwrap();
    let actions = randn(&[b, k, 2], 50);
    let run = |wm: &WorldModel| {
        wm.imagine(
            WarmUp {
                context: ContextInput::Frames(&frames),
                actions: &actions,
                psi: None,
            },
            horizon,
            &mut ChaCha8Rng::seed_from_u64(3),
            |h, _z, _psi| h.narrow(1, 0, 2).unwrap().tanh(),
            |psi, _a, _alive| Ok(psi.clone()),
        )
        .unwrap()
    };
    let (a, c) = (run(&free), run(&ruled_model));
    let rows = |x: &Tensor| x.to_vec1::<f32>().unwrap();
    let (mut kept, mut ended) = (0, 0);
    for t in 0..horizon {
        assert_eq!(
            a.latents[t].to_vec2::<f32>().unwrap(),
            c.latents[t].to_vec2::<f32>().unwrap()
        );
        assert_eq!(rows(&a.rewards[t]), rows(&c.rewards[t]));
        let (z_next, h_next) = if t + 1 < horizon {
            (&a.latents[t + 1], &a.hidden[t + 1])
        } else {
            (&a.final_latent, &a.final_hidden)
        };
        let read = free
            .privileged(&Tensor::cat(&[z_next, h_next], 1).unwrap())
            .unwrap()
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert_eq!(read[0].len(), plain.privileged_outputs());
        let (plain_c, ruled_c) = (rows(&a.continues[t]), rows(&c.continues[t]));
        for i in 0..b {
            let inside = keep(&read[i]);
            kept += usize::from(inside);
            ended += usize::from(!inside);
            let expected = if inside { plain_c[i] } else { 0.0 };
            assert_eq!(ruled_c[i], expected, "step {t}, sample {i}");
        }
    }
    assert!(
        kept > 0 && ended > 0,
        "the check needs readings on both sides of the limits: {kept} kept, {ended} ended"
    );
}

/// The refusal `WorldModel::new` gives `config`, which must name each of `names`.
fn refusal_names(config: dynadreamer_core::wm::model::WmConfig, names: &[&str]) {
    let err =
        dynadreamer_core::wm::model::WorldModel::new(&Params::seeded(1, &Device::Cpu), config)
            .err()
            .expect("refused")
            .to_string();
    for name in names {
        assert!(err.contains(name), "`{name}` missing from: {err}");
    }
}

/// With `imagined_lane_limit`, each imagined step's continuation is the head's ĉ times the
/// simulator's lane rule on the privileged head's reading of the state the action leads into.
#[test]
fn imagined_lane_limit_multiplies_the_continuation_by_the_lane_rule_on_the_next_state() {
    use dynadreamer_core::wm::model::{WmConfig, WmVariant};
    let plain = WmConfig {
        variant: WmVariant::Storm,
        privileged_weight: 1.0,
        ..WmConfig::smoke()
    };
    let limit = 0.8;
    let ruled = WmConfig {
        imagined_lane_limit: limit,
        ..plain.clone()
    };
    check_imagined_rule(plain.clone(), ruled, |read| read[0].abs() <= limit as f32);
    // The rule reads the head: without one it is refused, naming both settings.
    refusal_names(
        WmConfig {
            imagined_lane_limit: 1.0,
            ..WmConfig::smoke()
        },
        &["imagined_lane_limit", "privileged_weight"],
    );
    refusal_names(
        WmConfig {
            imagined_lane_limit: f64::NAN,
            ..plain
        },
        &["imagined_lane_limit"],
    );
}

/// With `imagined_clearance_limit`, the continuation is also 0 where the head reads the
/// clearance ahead (its ninth output, in units of `CLEARANCE_RANGE`) under the limit in metres;
/// with both rules a state must pass both.
#[test]
fn imagined_clearance_limit_ends_imagination_where_the_head_reads_traffic_too_close() {
    use dynadreamer_core::sim::clearance::CLEARANCE_RANGE;
    use dynadreamer_core::wm::model::{WmConfig, WmVariant};
    let plain = WmConfig {
        variant: WmVariant::Storm,
        privileged_weight: 1.0,
        privileged_clearance: true,
        ..WmConfig::smoke()
    };
    let (lane, metres) = (0.8, 3.0);
    let clear = move |read: &[f32]| read[8] * CLEARANCE_RANGE as f32 >= metres as f32;
    let collision_rule = WmConfig {
        imagined_clearance_limit: metres,
        ..plain.clone()
    };
    check_imagined_rule(plain.clone(), collision_rule.clone(), clear);
    let both = WmConfig {
        imagined_lane_limit: lane,
        ..collision_rule
    };
    check_imagined_rule(plain.clone(), both, move |read| {
        read[0].abs() <= lane as f32 && clear(read)
    });
    refusal_names(
        WmConfig {
            imagined_clearance_limit: metres,
            privileged_weight: 1.0,
            ..WmConfig::smoke()
        },
        &["imagined_clearance_limit", "privileged_clearance"],
    );
    refusal_names(
        WmConfig {
            privileged_clearance: true,
            ..WmConfig::smoke()
        },
        &["privileged_clearance", "privileged_weight"],
    );
    for out_of_range in [-1.0, CLEARANCE_RANGE, f64::NAN] {
        refusal_names(
            WmConfig {
                imagined_clearance_limit: out_of_range,
                ..plain.clone()
            },
            &["imagined_clearance_limit"],
        );
    }
}

/// VD-STORM's actor reads ψ_t after [z_t, h_{t−1}] (the paper's injection variant, tex l. 526),
/// the other methods ignore it, and VD-STORM without ψ is an error; its imagination hands the
/// actor each step's ψ and the final state's.
#[test]
fn vd_storm_feeds_psi_to_the_actor_only() {
    use dynadreamer_core::wm::model::{WmConfig, WmVariant, WorldModel};
    let config = WmConfig {
        variant: WmVariant::VdStorm,
        ..WmConfig::smoke()
    };
    let (latent, width, context) = (config.tokenizer.latent(), config.width, config.context);
    assert_eq!(config.actor_inputs(), latent + width + context);
    assert_eq!(WmConfig::smoke().actor_inputs(), latent + width);
    let params = Params::seeded(3, &Device::Cpu);
    let wm = WorldModel::new(&params, config.clone()).unwrap();
    let z = randn(&[2, latent], 1);
    let h = randn(&[2, width], 2);
    let psi = randn(&[2, context], 3);
    let features = wm.actor_features(&z, &h, Some(&psi)).unwrap();
    let expected = Tensor::cat(&[&z, &h, &psi], 1).unwrap();
    assert_eq!(max_abs_diff(&features, &expected), 0.0);
    let err = wm.actor_features(&z, &h, None).unwrap_err().to_string();
    assert!(err.contains("ψ"), "{err}");
    // DynaDreamer's actor does not read ψ even when it is there.
    let dd = WorldModel::new(&Params::seeded(3, &Device::Cpu), WmConfig::smoke()).unwrap();
    let plain = dd.actor_features(&z, &h, Some(&psi)).unwrap();
    assert_eq!(plain.dims(), &[2, latent + width]);
}
