//! World model building blocks: KV-cache stepping equals the parallel forward, AdaLN at
//! initialisation, RoPE's relative positions, the distributions and free bits, the tokenizer
//! (the whole model: `world_model.rs`).

use candle_core::{DType, Device, Tensor, D};
use dynadreamer_core::nn::{layer_norm, Params};
use dynadreamer_core::wm::dist::{
    categorical_kl, kl_losses, straight_through_sample, symexp, symlog, unimix_probs, TwoHot,
};
use dynadreamer_core::wm::transformer::{rope, BlockKind, KvCache, Transformer, TransformerConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

mod common;
use common::*;

fn config(block: BlockKind) -> TransformerConfig {
    TransformerConfig {
        layers: 2,
        width: 32,
        heads: 4,
        ffn: 64,
        max_len: 16,
        context: 8,
        block,
    }
}

/// Moves every zero-initialised modulation weight off zero, so the test exercises AdaLN and
/// PreMod for real.
fn perturbed(block: BlockKind) -> Transformer {
    let params = Params::seeded(3, &Device::Cpu);
    let t = Transformer::new(&params, config(block)).unwrap();
    for (i, (_name, var)) in params.vars().into_iter().enumerate() {
        let noise = randn(var.dims(), 100 + i as u64).affine(0.2, 0.0).unwrap();
        var.set(&(var.as_tensor() + noise).unwrap()).unwrap();
    }
    t
}

#[test]
fn kv_cache_stepping_equals_the_parallel_forward() {
    for block in [BlockKind::Modulated, BlockKind::PostNorm] {
        let t = perturbed(block);
        let (b, steps) = (3, 10);
        let x = randn(&[b, steps, 32], 1);
        // A different ψ at every step.
        let psi = randn(&[b, steps, 8], 2);
        let parallel = t.forward(&x, Some(&psi), &mut KvCache::new()).unwrap();
        let mut cache = KvCache::new();
        let mut stepped = Vec::new();
        for s in 0..steps {
            let xs = x.narrow(1, s, 1).unwrap();
            let ps = psi.narrow(1, s, 1).unwrap();
            stepped.push(t.forward(&xs, Some(&ps), &mut cache).unwrap());
        }
        assert_eq!(cache.len(), steps);
        let stepped = Tensor::cat(&stepped, 1).unwrap();
        let diff = max_abs_diff(&parallel, &stepped);
        assert!(diff <= 1e-4, "{block:?}: max |parallel − stepped| = {diff}");
        // Chunks of several tokens after a cached prefix agree too.
        let mut cache = KvCache::new();
        let first = t
            .forward(
                &x.narrow(1, 0, 4).unwrap(),
                Some(&psi.narrow(1, 0, 4).unwrap()),
                &mut cache,
            )
            .unwrap();
        let rest = t
            .forward(
                &x.narrow(1, 4, 6).unwrap(),
                Some(&psi.narrow(1, 4, 6).unwrap()),
                &mut cache,
            )
            .unwrap();
        let chunked = Tensor::cat(&[first, rest], 1).unwrap();
        assert!(
            max_abs_diff(&parallel, &chunked) <= 1e-4,
            "{block:?} chunked"
        );
    }
}

#[test]
fn cached_entries_keep_the_psi_they_were_made_with() {
    // PreMod writes ψ into the cache: changing ψ of past tokens changes the present output,
    // changing it for future tokens does not.
    let t = perturbed(BlockKind::Modulated);
    let x = randn(&[1, 6, 32], 4);
    let psi = randn(&[1, 6, 8], 5);
    let out = t.forward(&x, Some(&psi), &mut KvCache::new()).unwrap();
    let mut past = psi.to_vec3::<f32>().unwrap();
    past[0][0][0] += 1.0;
    let psi_past = Tensor::new(past, &Device::Cpu).unwrap();
    let out_past = t.forward(&x, Some(&psi_past), &mut KvCache::new()).unwrap();
    let last = |o: &Tensor| o.narrow(1, 5, 1).unwrap();
    assert!(max_abs_diff(&last(&out), &last(&out_past)) > 1e-4);
    let mut future = psi.to_vec3::<f32>().unwrap();
    future[0][5][0] += 1.0;
    let psi_future = Tensor::new(future, &Device::Cpu).unwrap();
    let out_future = t
        .forward(&x, Some(&psi_future), &mut KvCache::new())
        .unwrap();
    let first = |o: &Tensor| o.narrow(1, 0, 5).unwrap();
    assert_eq!(max_abs_diff(&first(&out), &first(&out_future)), 0.0);
}

#[test]
fn zero_initialised_adaln_is_layer_norm_then_the_block_scaled_by_half() {
    // One layer, one token: attention over a single position returns its value, so the block
    // is u + 0.5·W_o W_v LN(u), then u + 0.5·FFN(LN(u)), then the final LN.
    let params = Params::seeded(9, &Device::Cpu);
    let c = TransformerConfig {
        layers: 1,
        ..config(BlockKind::Modulated)
    };
    let t = Transformer::new(&params, c).unwrap();
    let x = randn(&[2, 1, 32], 6);
    let psi = randn(&[2, 1, 8], 7);
    let out = t.forward(&x, Some(&psi), &mut KvCache::new()).unwrap();
    let vars = params.vars();
    let get = |n: &str| vars[n].as_tensor().clone();
    let linear = |x: &Tensor, name: &str| {
        x.broadcast_matmul(&get(&format!("{name}.weight")).t().unwrap())
            .unwrap()
            .broadcast_add(&get(&format!("{name}.bias")))
            .unwrap()
    };
    let ln = |x: &Tensor| layer_norm(x, 1e-5).unwrap();
    let qkv = linear(&ln(&x), "blocks.0.attn.qkv");
    let v = qkv.narrow(D::Minus1, 64, 32).unwrap();
    let u = (&x + linear(&v, "blocks.0.attn.out").affine(0.5, 0.0).unwrap()).unwrap();
    let hidden = linear(&ln(&u), "blocks.0.ffn.in").silu().unwrap();
    let u = (&u
        + linear(&hidden, "blocks.0.ffn.out")
            .affine(0.5, 0.0)
            .unwrap())
    .unwrap();
    let expected = ln(&u);
    assert!(max_abs_diff(&out, &expected) < 1e-5);
    // And ψ has no effect yet.
    let other = t
        .forward(&x, Some(&randn(&[2, 1, 8], 8)), &mut KvCache::new())
        .unwrap();
    assert_eq!(max_abs_diff(&out, &other), 0.0);
}

#[test]
fn rope_scores_depend_only_on_the_position_difference() {
    let q = randn(&[1, 1, 1, 16], 10);
    let k = randn(&[1, 1, 1, 16], 11);
    let score = |i: usize, j: usize| {
        let qr = rope(&q, i).unwrap();
        let kr = rope(&k, j).unwrap();
        (qr * kr)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    for (i, j) in [(3, 1), (7, 7), (2, 9)] {
        for shift in [1, 5, 40] {
            let (a, b) = (score(i, j), score(i + shift, j + shift));
            assert!((a - b).abs() < 1e-4, "({i},{j}) shift {shift}: {a} vs {b}");
        }
    }
    // A different difference gives a different score.
    assert!((score(3, 1) - score(3, 2)).abs() > 1e-3);
    // RoPE keeps norms.
    let n0 = q
        .sqr()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let n1 = rope(&q, 13)
        .unwrap()
        .sqr()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!((n0 - n1).abs() < 1e-4);
}

#[test]
fn every_transformer_parameter_receives_a_gradient() {
    for block in [BlockKind::Modulated, BlockKind::PostNorm] {
        let params = Params::seeded(4, &Device::Cpu);
        let t = Transformer::new(&params, config(block)).unwrap();
        // Zero-initialised modulation blocks gradients below it until it moves: move it.
        for (i, (_n, var)) in params.vars().into_iter().enumerate() {
            let noise = randn(var.dims(), 300 + i as u64).affine(0.05, 0.0).unwrap();
            var.set(&(var.as_tensor() + noise).unwrap()).unwrap();
        }
        let x = randn(&[2, 5, 32], 12);
        let psi = randn(&[2, 5, 8], 13);
        let y = t.forward(&x, Some(&psi), &mut KvCache::new()).unwrap();
        let loss = (y * randn(&[2, 5, 32], 14)).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let missing = dynadreamer_core::nn::missing_gradients(&params.vars(), &grads).unwrap();
        assert!(missing.is_empty(), "{block:?}: no gradient for {missing:?}");
    }
}

#[test]
fn symlog_and_two_hot_round_trip() {
    for x in [-1234.5f32, -3.0, -0.2, 0.0, 0.7, 5.0, 98765.0] {
        assert!(
            (symexp(symlog(x)) - x).abs() <= 1e-4 * x.abs().max(1.0),
            "{x}"
        );
    }
    let bins = TwoHot::paper();
    assert_eq!(bins.bins.len(), 255);
    for x in [-50.0f32, -1.0, -0.01, 0.0, 0.3, 2.0, 17.0, 300.0] {
        let enc = bins.encode(x);
        assert!((enc.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!(enc.iter().filter(|w| **w > 0.0).count() <= 2);
        let dec = bins.decode(&enc);
        assert!((dec - x).abs() <= 1e-3 * x.abs().max(1.0), "{x} → {dec}");
    }
}

#[test]
fn unimix_probabilities_sum_to_one_and_keep_every_class_alive() {
    let logits = randn(&[4, 32, 32], 20).affine(30.0, 0.0).unwrap();
    let probs = unimix_probs(&logits, 0.01).unwrap();
    let sums = probs
        .sum(D::Minus1)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-5));
    let min = probs.min_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(min >= 0.01 / 32.0 * 0.999, "{min}");
    // Straight-through samples are one-hot in value.
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let s = straight_through_sample(&probs, &mut rng).unwrap();
    let rows = s
        .flatten_to(1)
        .unwrap()
        .reshape(((), 32))
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    for r in rows {
        assert!((r.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        assert_eq!(r.iter().filter(|v| (**v - 1.0).abs() < 1e-5).count(), 1);
    }
}

#[test]
fn kl_terms_honour_free_bits() {
    let q = unimix_probs(&randn(&[8, 32, 32], 21), 0.01).unwrap();
    // Identical distributions: KL 0, both losses clipped to exactly 1 with no gradient path.
    let all = Tensor::ones(8, DType::F32, &Device::Cpu).unwrap();
    let (l_dyn, l_rep, raw) = kl_losses(&q, &q, 1.0, &all).unwrap();
    assert!(raw.to_scalar::<f32>().unwrap().abs() < 1e-5);
    assert_eq!(l_dyn.to_scalar::<f32>().unwrap(), 1.0);
    assert_eq!(l_rep.to_scalar::<f32>().unwrap(), 1.0);
    // Far apart: the losses are the KL itself.
    let p = unimix_probs(&randn(&[8, 32, 32], 22).affine(20.0, 0.0).unwrap(), 0.01).unwrap();
    let (l_dyn, _, raw) = kl_losses(&q, &p, 1.0, &all).unwrap();
    let kl = categorical_kl(&q, &p)
        .unwrap()
        .mean_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(kl > 1.0);
    assert!((l_dyn.to_scalar::<f32>().unwrap() - kl).abs() < 1e-3 * kl);
    assert!((raw.to_scalar::<f32>().unwrap() - kl).abs() < 1e-3 * kl);
}

#[test]
fn tokenizer_shapes_at_64_and_128() {
    for size in [64, 128] {
        let params = Params::seeded(1, &Device::Cpu);
        let tok = tokenizer(&params, size, 4, 32);
        let images = bev_batch(size, 2);
        let logits = tok.encode(&images).unwrap();
        assert_eq!(logits.dims(), [2, 32, 32]);
        let decoded = tok.decode(&logits.flatten_from(1).unwrap()).unwrap();
        assert_eq!(decoded.dims(), [2, 3, size, size]);
        let wrong = bev_batch(if size == 64 { 128 } else { 64 }, 1);
        assert!(tok.encode(&wrong).is_err());
    }
}

#[test]
fn decoding_sampled_latents_by_their_columns_equals_the_dense_decode() {
    let params = Params::seeded(3, &Device::Cpu);
    let tok = tokenizer(&params, 64, 4, 32);
    let columns = tok.from_latent_columns().unwrap();
    let logits = tok.encode(&bev_batch(64, 3)).unwrap();
    let probs = candle_nn::ops::softmax_last_dim(&logits).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let sample = straight_through_sample(&probs, &mut rng)
        .unwrap()
        .flatten_from(1)
        .unwrap();
    let floats = sample.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let dense = tok
        .decode(&sample)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let by_columns = tok
        .decode_sampled(&floats, &columns)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let worst = dense
        .iter()
        .zip(&by_columns)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-5, "largest difference {worst}");
    // Probabilities are not one-hot: the dense path, bit for bit.
    let soft = probs.flatten_from(1).unwrap();
    let soft_floats = soft.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(
        tok.decode_sampled(&soft_floats, &columns)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap(),
        tok.decode(&soft)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    );
}

#[test]
fn tokenizer_overfits_a_tiny_batch_through_straight_through_samples() {
    let params = Params::seeded(2, &Device::Cpu);
    let tok = tokenizer(&params, 64, 8, 32);
    let images = bev_batch(64, 4);
    let mut opt = dynadreamer_core::optim::Adam::new(params.vars().into_values(), 2e-3).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut losses = Vec::new();
    for _ in 0..60 {
        let probs = unimix_probs(&tok.encode(&images).unwrap(), 0.01).unwrap();
        let z = straight_through_sample(&probs, &mut rng).unwrap();
        let decoded = tok.decode(&z.flatten_from(1).unwrap()).unwrap();
        let loss = tok.reconstruction_loss(&decoded, &images).unwrap();
        losses.push(loss.to_scalar::<f32>().unwrap());
        opt.backward_step(&loss).unwrap();
    }
    let (first, last) = (losses[0], losses[losses.len() - 1]);
    eprintln!("reconstruction {first} → {last}");
    // Measured: 578 → 59 (×0.10) in 60 updates.
    assert!(last < 0.2 * first, "reconstruction {first} → {last}");
}

/// The page's integer decoder against the float one, on the committed DynaDreamer export and
/// latents sampled from real BEV frames: the frames agree to a few thousandths, and as u8
/// pixels differ by at most one level (about 2 % do).
#[test]
fn the_integer_decoder_matches_the_float_decoder_of_the_committed_export() {
    use dynadreamer_core::wm::tokenizer::{QuantizedDecoder, Tokenizer, TokenizerConfig};
    let bytes = std::fs::read("../www/weights/wm.safetensors").unwrap();
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).unwrap();
    let params = Params::loaded(
        dynadreamer_core::quant::dequantise_all(tensors).unwrap(),
        &Device::Cpu,
    );
    let config = TokenizerConfig {
        image: 64,
        channels: 32,
        groups: 32,
        classes: 32,
    };
    let tok = Tokenizer::new(&params.pp("tokenizer"), config).unwrap();
    let logits = tok.encode(&bev_batch(64, 8)).unwrap();
    let probs = candle_nn::ops::softmax_last_dim(&logits).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let sample = straight_through_sample(&probs, &mut rng)
        .unwrap()
        .flatten_from(1)
        .unwrap();
    let floats = sample.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let columns = tok.from_latent_columns().unwrap();
    let float_frames = tok
        .decode_sampled(&floats, &columns)
        .unwrap()
        .permute((0, 2, 3, 1))
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let integer_frames = QuantizedDecoder::new(&tok)
        .unwrap()
        .decode(&floats)
        .unwrap();
    assert_eq!(integer_frames.len(), float_frames.len());
    let clamp = |v: f32| v.clamp(0.0, 1.0);
    let mse = float_frames
        .iter()
        .zip(&integer_frames)
        .map(|(a, b)| (clamp(*a) - clamp(*b)).powi(2) as f64)
        .sum::<f64>()
        / float_frames.len() as f64;
    let psnr = -10.0 * mse.max(1e-20).log10();
    let worst = float_frames
        .iter()
        .zip(&integer_frames)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    let u8_of = |v: f32| (clamp(v) * 255.0).round() as i32;
    let differing = float_frames
        .iter()
        .zip(&integer_frames)
        .filter(|(a, b)| u8_of(**a) != u8_of(**b))
        .count();
    let level_gap = float_frames
        .iter()
        .zip(&integer_frames)
        .map(|(a, b)| (u8_of(*a) - u8_of(*b)).abs())
        .max()
        .unwrap();
    let share = differing as f64 / float_frames.len() as f64;
    println!("integer against float decoder: PSNR {psnr:.1} dB, largest difference {worst:.2e}, u8 values differing {share:.4}");
    assert!(psnr > 50.0, "PSNR {psnr} dB");
    assert!(worst < 1e-2, "largest difference {worst}");
    // The largest difference is under half a level: a value differs only by rounding to the
    // other side of a half, and by one level.
    assert!(level_gap <= 1, "u8 values {level_gap} levels apart");
    assert!(
        share < 0.05,
        "{differing} u8 values of {} differ",
        float_frames.len()
    );
}

/// The integer decoder's fingerprint; `web/tests/determinism.rs` checks the same golden file
/// in wasm.
const GOLDEN_QUANTIZED_DECODE: &str = include_str!("golden/quantized_decode_seed0_4.hex");

#[test]
fn integer_decoder_fingerprint_is_the_golden_value() {
    use dynadreamer_core::wm::tokenizer::quantized_decode_fingerprint;
    let cpu_tokenizer = || dynadreamer_core::wm::model::WmConfig::cpu().tokenizer;
    let hash = quantized_decode_fingerprint(cpu_tokenizer(), 0, 4).unwrap();
    assert_eq!(hash, GOLDEN_QUANTIZED_DECODE.trim());
    assert_ne!(
        quantized_decode_fingerprint(cpu_tokenizer(), 1, 4).unwrap(),
        hash
    );
}
