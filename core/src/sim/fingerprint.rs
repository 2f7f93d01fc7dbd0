//! Determinism fingerprints (DESIGN.md §3): hashes of a world's or a vehicle's trajectory that
//! must come out the same natively and in wasm, checked against golden values in both.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::env::{DrivingEnv, EnvConfig, EnvError, ResetOptions, Scenario, Step};
use super::expert::Expert;
use super::fleet::{self, SpecError, VehicleInstance};
use super::maneuver::random_drive_hash;
use crate::util::TrajectoryHash;

/// Hash of an episode's ego states and rewards: the determinism fingerprint of the world.
pub fn hash_step(hash: &mut TrajectoryHash, step: &Step) {
    hash.f64s(&step.info.ego.to_array());
    hash.f64s(&[step.reward, step.info.position[0], step.info.position[1]]);
}

/// The world's determinism fingerprint: `steps` env steps of `scenario` driven by the expert
/// (training pool, randomised, no rendering), starting from `seed` and resetting with the next
/// seed whenever an episode ends, hashed over every step's ego state, reward and position.
pub fn world(scenario: Scenario, seed: u64, steps: usize) -> Result<String, EnvError> {
    world_frames(scenario, seed, steps, None)
}

/// [`world`], rendering `bev` × `bev` frames when given and hashing every frame's pixels
/// as well: the renderer's determinism fingerprint.
pub fn world_frames(
    scenario: Scenario,
    seed: u64,
    steps: usize,
    bev: Option<usize>,
) -> Result<String, EnvError> {
    let mut config = EnvConfig::new(scenario);
    config.render = false;
    if let Some(size) = bev {
        config = config.with_bev_size(size);
    }
    let mut env = DrivingEnv::new(config)?;
    let options = ResetOptions::default();
    let mut episode_seed = seed;
    env.reset(episode_seed, &options)?;
    let mut expert = Expert::new();
    let mut hash = TrajectoryHash::new();
    for _ in 0..steps {
        let action = expert.act(&mut env);
        let step = env.step_action(action)?;
        hash_step(&mut hash, &step);
        hash.bytes(&step.obs.bev);
        if step.terminated || step.truncated {
            episode_seed += 1;
            env.reset(episode_seed, &options)?;
            expert = Expert::new();
        }
    }
    Ok(hash.hex())
}

/// The determinism fingerprint of a fleet vehicle: a randomised instance drawn with `seed`,
/// driven by [`RandomDriver`] with the same seed for `steps` steps. Checked against a golden
/// value natively and in wasm.
pub fn vehicle(vehicle: &str, seed: u64, steps: usize) -> Result<String, SpecError> {
    let spec = fleet::vehicle(vehicle)?;
    let instance = VehicleInstance::randomised(&spec, &mut ChaCha8Rng::seed_from_u64(seed));
    Ok(random_drive_hash(&instance, seed, steps).hex())
}
