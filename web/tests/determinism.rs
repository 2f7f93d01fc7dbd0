//! Runs under `wasm-pack test --node web`: the chassis and the whole driving world are
//! bit-identical in wasm and natively.

use dynadreamer_web::{bev_fingerprint, chassis_fingerprint, vehicle_names, world_fingerprint};
use wasm_bindgen_test::wasm_bindgen_test;

const GOLDEN_FINGERPRINT: &str =
    include_str!("../../core/tests/golden/chassis_model3_seed7_500.hex");

#[wasm_bindgen_test]
fn chassis_fingerprint_matches_the_native_golden_value() {
    assert_eq!(
        chassis_fingerprint("Model3", 7, 500).unwrap(),
        GOLDEN_FINGERPRINT.trim()
    );
}

#[wasm_bindgen_test]
fn fleet_has_nineteen_vehicles() {
    let names = vehicle_names();
    assert_eq!(names.len(), 19);
    assert!(names.iter().any(|n| n == "Microlino") && names.iter().any(|n| n == "Fusorosa"));
}

const GOLDEN_WORLD: &str = include_str!("../../core/tests/golden/world_urban_seed11_500.hex");

#[wasm_bindgen_test]
fn world_fingerprint_matches_the_native_golden_value() {
    assert_eq!(
        world_fingerprint("urban", 11, 500).unwrap(),
        GOLDEN_WORLD.trim()
    );
}

#[wasm_bindgen_test]
fn rendered_fingerprints_match_the_native_golden_values() {
    let golden = [
        (
            128,
            include_str!("../../core/tests/golden/bev_urban_seed11_200_128.hex"),
        ),
        (
            64,
            include_str!("../../core/tests/golden/bev_urban_seed11_200_64.hex"),
        ),
    ];
    for (size, hash) in golden {
        assert_eq!(
            bev_fingerprint("urban", 11, 200, size).unwrap(),
            hash.trim(),
            "{size} px"
        );
    }
}

#[wasm_bindgen_test]
fn bad_scenario_is_an_error_not_a_panic() {
    assert!(world_fingerprint("moon", 1, 10).is_err());
}

/// The integer decoder gives the native golden fingerprint: the same bits in wasm (simd128
/// `i32x4.dot_i16x8_s`) as natively (SSE2 `pmaddwd`).
#[wasm_bindgen_test]
fn integer_decoder_fingerprint_matches_the_native_golden_value() {
    let cpu_tokenizer = dynadreamer_core::wm::model::WmConfig::cpu().tokenizer;
    assert_eq!(
        dynadreamer_core::wm::tokenizer::quantized_decode_fingerprint(cpu_tokenizer, 0, 4).unwrap(),
        include_str!("../../core/tests/golden/quantized_decode_seed0_4.hex").trim()
    );
}

/// The gemm kernels run in wasm and time against candle's built-in ones (figures printed).
#[wasm_bindgen_test]
fn tokenizer_speed_reports_both_kernel_sets() {
    let json = dynadreamer_web::tokenizer_speed(2, 1).unwrap();
    wasm_bindgen_test::console_log!("tokenizer speed (wasm, batch 2): {json}");
    for key in [
        "\"candle\"",
        "\"fast\"",
        "decode_ms",
        "train_step_ms",
        "decode_speedup",
        "integer_decode_ms",
    ] {
        assert!(json.contains(key), "{key} in {json}");
    }
}

/// n deterministic values in [−1, 1], shifted by `seed`: the kernel tests' inputs.
fn values(n: usize, seed: usize) -> Vec<f32> {
    (0..n)
        .map(|i| (((i + seed) * 7919) % 199) as f32 / 99.0 - 1.0)
        .collect()
}

/// The linear layer equals candle's x·Wᵀ + b in wasm, through its dot-product path (up to four
/// rows) and through gemm (five), at sizes with and without a remainder of 16 inputs.
#[wasm_bindgen_test]
fn linear_matches_candle_in_wasm_for_few_and_many_rows() {
    use candle_core::{Device, Tensor};
    for (rows, inputs, outputs) in [(1, 1024, 256), (1, 37, 3), (4, 1280, 7), (5, 64, 33)] {
        let x = Tensor::from_vec(values(rows * inputs, 1), (rows, inputs), &Device::Cpu).unwrap();
        let w =
            Tensor::from_vec(values(outputs * inputs, 2), (outputs, inputs), &Device::Cpu).unwrap();
        let b = Tensor::from_vec(values(outputs, 3), outputs, &Device::Cpu).unwrap();
        let fast = dynadreamer_core::kernels::linear::linear(&x, &w, &b).unwrap();
        let reference = x
            .matmul(&w.t().unwrap())
            .unwrap()
            .broadcast_add(&b)
            .unwrap();
        let worst = (&fast - &reference)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let scale = reference
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(
            worst <= 1e-5 * scale.max(1.0),
            "{rows}×{inputs}→{outputs}: {worst}"
        );
    }
}

/// The gemm convolution equals candle's in wasm too (simd128 kernels), forward and backward.
#[wasm_bindgen_test]
fn gemm_conv_matches_candle_in_wasm() {
    use candle_core::{Device, Tensor, Var};
    let x = Var::from_vec(values(2 * 3 * 16 * 16, 1), (2, 3, 16, 16), &Device::Cpu).unwrap();
    let w = Var::from_vec(values(8 * 3 * 4 * 4, 2), (8, 3, 4, 4), &Device::Cpu).unwrap();
    let b = Var::from_vec(values(8, 3), 8, &Device::Cpu).unwrap();
    let fast = dynadreamer_core::kernels::conv::conv2d(&x, &w, &b, 2, 1).unwrap();
    let reference = x
        .conv2d(&w, 1, 2, 1, 1)
        .unwrap()
        .broadcast_add(&b.reshape((1, 8, 1, 1)).unwrap())
        .unwrap();
    let max = |t: &Tensor| {
        t.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let rel = |a: &Tensor, r: &Tensor| max(&(a - r).unwrap()) / max(r);
    assert!(rel(&fast, &reference) < 1e-5);
    let weights =
        Tensor::from_vec(values(fast.elem_count(), 4), fast.dims(), &Device::Cpu).unwrap();
    let g_fast = (&fast * &weights)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let g_ref = (&reference * &weights)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    for v in [&x, &w, &b] {
        let (a, r) = (g_fast.get(v).unwrap(), g_ref.get(v).unwrap());
        assert!(rel(a, r) < 1e-4, "gradient {}", rel(a, r));
    }
}

/// The demo API in wasm on seeded smoke weights in the export layout: 30 ticks with frames of
/// the right size, imagined frames that are not blank, θ̂ positive and finite; a truncated
/// weight buffer and a bad vehicle are errors, not panics.
#[wasm_bindgen_test]
fn demo_runs_an_episode_and_rejects_bad_input() {
    use dynadreamer_core::demo::{seeded_weights, ModelCard};
    use dynadreamer_web::demo::Demo;
    let card = ModelCard::smoke();
    let config = serde_json::to_string(&card).unwrap();
    let weights = seeded_weights(&card, 1).unwrap();
    let (wm, agent, ego) = (weights.wm, weights.actor, weights.egodyn.unwrap());
    let mut demo = Demo::new(&config, &wm, Some(agent.clone()), Some(ego.clone())).unwrap();
    assert!(demo.step().is_err(), "step before reset is an error");
    assert!(demo.reset(start("urban", "Batmobile", 1, 4)).is_err());
    demo.reset(start("urban", "Microlino", 1, 4)).unwrap();
    let side = demo.frame_size();
    for _ in 0..30 {
        let t = demo.step().unwrap();
        assert_eq!(t.bev().len(), side * side * 4);
        assert_eq!(t.imagined_count(), 4);
        let frames = t.imagined();
        assert_eq!(frames.len(), 4 * side * side * 4);
        assert!(
            frames.iter().any(|&p| p != frames[0]),
            "imagined frames are not blank"
        );
        let theta = theta_hat(&t);
        assert_eq!(theta.len(), 7);
        assert!(theta.iter().all(|v| v.is_finite() && *v > 0.0));
        if !readout(&t)["end"].is_null() {
            demo.reset(start("urban", "Microlino", 2, 4)).unwrap();
        }
    }
    // Who drives: the agent by default, the expert on request; bad names and an agent without
    // actor weights are errors, and the demo keeps working after them.
    assert_eq!(demo.driver(), "agent");
    assert!(demo.set_driver("autopilot").is_err());
    demo.set_driver("expert").unwrap();
    demo.reset(start("urban", "Fusorosa", 3, 4)).unwrap();
    assert_eq!(demo.driver(), "expert");
    for _ in 0..10 {
        assert_eq!(demo.step().unwrap().imagined_count(), 4);
    }
    let mut expert_only = Demo::new(&config, &wm, None, Some(ego.clone())).unwrap();
    assert_eq!(expert_only.driver(), "expert");
    assert!(expert_only.set_driver("agent").is_err());
    expert_only
        .reset(start("highway", "Microlino", 1, 2))
        .unwrap();
    assert!(expert_only.step().is_ok());
    assert!(Demo::new(&config, &wm[..wm.len() / 3], Some(agent), Some(ego)).is_err());
}

/// The committed demo weights (www/weights, `dynadreamer export --half --q8`) loaded from bytes as
/// the page loads them: a 50-step Microlino episode with the 16-frame imagined strip, frames of
/// the right size, imagined frames that are not blank, θ̂ inside the head's range throughout;
/// the decoder of other workers gives the same frames; truncated weights are an error.
#[wasm_bindgen_test]
fn committed_weights_drive_a_zero_shot_episode() {
    use dynadreamer_web::demo::{Demo, FrameDecoder};
    let config = include_str!("../../www/weights/config.json");
    let wm = include_bytes!("../../www/weights/wm.safetensors");
    let actor = include_bytes!("../../www/weights/actor.safetensors").to_vec();
    let ego = include_bytes!("../../www/weights/egodyn.safetensors").to_vec();
    let mut demo = Demo::new(config, wm, Some(actor.clone()), Some(ego.clone())).unwrap();
    let range = demo.theta_range();
    assert_eq!(range.len(), 14);
    let side = demo.frame_size();
    let decoder = FrameDecoder::new(config, wm).unwrap();
    let mut steps = 0;
    let mut seed = 0;
    demo.reset(start("urban", "Microlino", seed, 16)).unwrap();
    while steps < 50 {
        let t = demo.step().unwrap();
        steps += 1;
        assert_eq!(t.bev().len(), side * side * 4);
        assert_eq!(t.imagined_count(), 16);
        let frames = t.imagined();
        assert_eq!(frames.len(), 16 * side * side * 4);
        let first = &frames[..side * side * 4];
        let (lo, hi) = first
            .chunks(4)
            .fold((255u8, 0u8), |(lo, hi), p| (lo.min(p[1]), hi.max(p[1])));
        assert!(hi - lo > 30, "imagined frame is not blank ({lo}..{hi})");
        let theta = theta_hat(&t);
        assert_eq!(theta.len(), 7);
        for k in 0..7 {
            assert!(
                theta[k] >= range[k] * 0.999 && theta[k] <= range[7 + k] * 1.001,
                "θ̂[{k}] = {} outside [{}, {}]",
                theta[k],
                range[k],
                range[7 + k]
            );
        }
        if steps == 1 {
            // Latents decoded elsewhere: the same pixels (a second session, same seed).
            let mut other = Demo::new(config, wm, Some(actor.clone()), Some(ego.clone())).unwrap();
            other.set_decode_inline(false);
            other.reset(start("urban", "Microlino", seed, 16)).unwrap();
            let o = other.step().unwrap();
            assert_eq!(decoder.decode(&o.imagined_latents()).unwrap(), frames);
        }
        if !readout(&t)["end"].is_null() {
            seed += 1;
            demo.reset(start("urban", "Microlino", seed, 16)).unwrap();
        }
    }
    assert!(Demo::new(config, &wm[..wm.len() - 1000], Some(actor), Some(ego)).is_err());
    assert!(FrameDecoder::new(config, &wm[..100]).is_err());
}

fn start(scenario: &str, vehicle: &str, seed: u64, horizon: usize) -> wasm_bindgen::JsValue {
    let start = dynadreamer_core::demo::EpisodeStart::new(scenario, vehicle, seed, horizon);
    serde_wasm_bindgen::to_value(&start).unwrap()
}

fn readout(tick: &dynadreamer_web::demo::DemoTick) -> serde_json::Value {
    serde_wasm_bindgen::from_value(tick.readout().unwrap()).unwrap()
}

fn theta_hat(tick: &dynadreamer_web::demo::DemoTick) -> Vec<f32> {
    readout(tick)["thetaHat"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect()
}
