//! Helpers shared by the test files: smoke ego-dynamics models, a small logged dataset, random
//! tensors and BEV batches, tensor read-outs. Each test file uses some of them.

#![allow(dead_code)]

use candle_core::{Device, Tensor};
use dynadreamer_core::egodyn::data::{collect, Exploration};
use dynadreamer_core::egodyn::train::Trainer;
use dynadreamer_core::egodyn::{
    theta_f32, EgoDynConfig, EgoDynamics, Normaliser, Variant, STATE_DIM, THETA_DIM,
};
use dynadreamer_core::replay::Dataset;
use dynadreamer_core::sim::env::VehicleChoice;
use dynadreamer_core::sim::fleet::{self, VehicleInstance};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// State scales of the smoke models' normaliser.
pub const SCALE: [f32; STATE_DIM] = [5.0, 0.3, 1.0, 1.5, 0.15, 0.5];

pub fn model(variant: Variant) -> EgoDynamics {
    let config = EgoDynConfig::smoke().with_variant(variant);
    EgoDynamics::new(config, Normaliser::from_fleet(SCALE), &Device::Cpu).unwrap()
}

pub fn row(values: &[f32]) -> Tensor {
    Tensor::from_slice(values, (1, values.len()), &Device::Cpu).unwrap()
}

pub fn theta_of(name: &str) -> [f32; THETA_DIM] {
    theta_f32(&VehicleInstance::nominal(&fleet::vehicle(name).unwrap()).theta())
}

pub fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

pub fn small_data() -> Dataset {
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
pub fn trainer_on(data: &Dataset, config: EgoDynConfig) -> Trainer {
    let m = EgoDynamics::new(
        config,
        Normaliser::from_fleet(data.state_scale()),
        &Device::Cpu,
    )
    .unwrap();
    Trainer::new(m, data).unwrap()
}

pub fn randn(shape: &[usize], seed: u64) -> Tensor {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let data: Vec<f32> = (0..n)
        .map(|_| dynadreamer_core::util::uniform(&mut rng, -1.0, 1.0) as f32)
        .collect();
    Tensor::from_vec(data, shape, &Device::Cpu).unwrap()
}

pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// `count` urban BEV frames of `size` px as (count, 3, size, size) in [0, 1].
pub fn bev_batch(size: usize, count: usize) -> Tensor {
    use dynadreamer_core::sim::env::{DrivingEnv, EnvConfig, ResetOptions, Scenario};
    let mut config = EnvConfig::new(Scenario::Urban);
    config.bev_size = size;
    let mut env = DrivingEnv::new(config).unwrap();
    let (obs, _) = env.reset(4, &ResetOptions::default()).unwrap();
    let mut frames = vec![obs.bev];
    while frames.len() < count {
        let step = env.step([0.4, 0.05]).unwrap();
        frames.push(step.obs.bev);
        if step.terminated || step.truncated {
            frames.push(
                env.reset(5 + frames.len() as u64, &ResetOptions::default())
                    .unwrap()
                    .0
                    .bev,
            );
        }
    }
    frames.truncate(count);
    let data: Vec<f32> = frames.concat().iter().map(|&b| b as f32 / 255.0).collect();
    Tensor::from_vec(data, (count, size, size, 3), &Device::Cpu)
        .unwrap()
        .permute((0, 3, 1, 2))
        .unwrap()
        .contiguous()
        .unwrap()
}

/// A tokenizer for `image`-px frames with `channels` in its first conv layer and a latent of
/// `groups` × `groups` classes, its weights drawn in `params`.
pub fn tokenizer(
    params: &dynadreamer_core::nn::Params,
    image: usize,
    channels: usize,
    groups: usize,
) -> dynadreamer_core::wm::tokenizer::Tokenizer {
    use dynadreamer_core::wm::tokenizer::{Tokenizer, TokenizerConfig};
    let config = TokenizerConfig {
        image,
        channels,
        groups,
        classes: groups,
    };
    Tokenizer::new(params, config).unwrap()
}

/// A batch of `count` origins of `data`, every `every`-th, with `horizon` next steps, for the
/// window of `m`.
pub fn spaced_batch(
    data: &Dataset,
    m: &EgoDynamics,
    every: usize,
    count: usize,
    horizon: usize,
) -> dynadreamer_core::egodyn::loss::Batch {
    let idx: Vec<usize> = data
        .origins()
        .into_iter()
        .step_by(every)
        .take(count)
        .collect();
    data.batch(&idx, m.config.window, horizon, m.device())
        .unwrap()
}
