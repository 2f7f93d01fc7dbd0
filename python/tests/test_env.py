"""The Gymnasium environments: Gymnasium's own checker, seeding, episode ends, bad input and
vector stepping."""

import math
import os
import subprocess
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dynadreamer
from dynadreamer import DrivingEnv


@pytest.mark.parametrize("env_id", dynadreamer.ENV_IDS)
@pytest.mark.parametrize("observation", ["bev", "dict"])
def test_gymnasium_env_checker_passes(env_id, observation):
    env = gym.make(env_id, observation=observation, render_mode="rgb_array")
    # check_env raises on a failed check and warns on a doubtful one: any warning fails here.
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=False)


def drive(env, seed, steps, options=None):
    obs, info = env.reset(seed=seed, options=options)
    frames, rewards = [obs.copy()], []
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        action = np.clip(rng.normal(0.3, 0.3, 2), -1, 1).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        frames.append(obs.copy())
        rewards.append(reward)
        if terminated or truncated:
            break
    return np.stack(frames), np.array(rewards), info


def test_same_seed_same_observations_and_another_seed_another_episode():
    env = gym.make("DynaDreamer/Urban-v0")
    a_frames, a_rewards, a_info = drive(env, 3, 40)
    b_frames, b_rewards, b_info = drive(gym.make("DynaDreamer/Urban-v0"), 3, 40)
    assert np.array_equal(a_frames, b_frames)
    assert np.array_equal(a_rewards, b_rewards)
    assert a_info["theta"] == b_info["theta"]
    c_frames, _, _ = drive(env, 4, 40)
    assert not np.array_equal(a_frames[0], c_frames[0])
    # A reset without a seed goes on with the next episode seed, as `rollout --episodes` does.
    env.reset(seed=10)
    _, info = env.reset()
    assert info["seed"] == 11


def test_expert_episode_is_the_rust_rollout(tmp_path):
    """The expert's episode from Python hashes as `dynadreamer rollout --policy expert` does."""
    env = DrivingEnv("urban")
    env.reset(seed=7)
    steps = 0
    while True:
        _, _, terminated, truncated, info = env.step(env.expert_action())
        steps += 1
        if terminated or truncated:
            break
    rust = rollout_hash(seed=7)
    if rust is None:
        pytest.skip("no dynadreamer binary under target/ to compare with")
    assert env.trajectory_hash() == rust
    assert info["end"] in ("arrival", "collision", "outoflane", "timeout")
    assert steps > 10


def rollout_hash(seed):
    """`dynadreamer rollout`'s hash for the expert's urban episode of `seed`: from the binary
    that $DYNADREAMER_BIN names (CI sets it, so there the comparison always runs), else from a
    build under target/; None without either."""
    root = Path(__file__).resolve().parents[2]
    named = os.environ.get("DYNADREAMER_BIN")
    candidates = [Path(named)] if named else [root / "target" / p / "dynadreamer" for p in ("release", "debug")]
    for binary in candidates:
        if binary.exists() or named:
            out = subprocess.run(
                [str(binary), "rollout", "--scenario", "urban", "--policy", "expert",
                 "--episodes", "1", "--seed", str(seed), "--json"],
                check=True, capture_output=True, text=True,
            ).stdout
            import json

            return json.loads(out)["trajectory_hash"]
    return None


def test_terminated_and_truncated_follow_the_simulator():
    env = DrivingEnv("urban")
    # Full throttle, full left: the car leaves the lane within seconds.
    env.reset(seed=1)
    for _ in range(500):
        _, _, terminated, truncated, info = env.step([1.0, 1.0])
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert info["end"] in ("outoflane", "collision")
    # Standing still: the 500-step limit truncates, it does not terminate.
    env.reset(seed=1)
    for step in range(600):
        _, _, terminated, truncated, info = env.step([-1.0, 0.0])
        if terminated or truncated:
            break
    assert truncated and not terminated, info
    assert info["end"] == "timeout" and info["step"] == 500 and step == 499
    # Stepping an ended episode is an error, not a panic.
    with pytest.raises(ValueError, match="reset"):
        env.step([0.0, 0.0])


def test_info_carries_reward_terms_end_theta_and_ego_state():
    env = DrivingEnv("highway", bev_size=128, observation="dict")
    obs, info = env.reset(seed=2, options={"vehicle": "Microlino", "randomise": False})
    assert obs["bev"].shape == (128, 128, 3) and obs["bev"].dtype == np.uint8
    assert info["vehicle"] == "Microlino" and info["end"] is None
    assert set(info["theta"]) == set(dynadreamer.THETA_NAMES)
    obs, reward, _, _, info = env.step([0.5, 0.0])
    assert set(info["reward_terms"]) == set(dynadreamer.REWARD_TERMS)
    assert math.isclose(sum(info["reward_terms"].values()), reward, rel_tol=1e-9, abs_tol=1e-9)
    assert np.allclose(obs["ego"], info["ego_state"], rtol=1e-6)
    assert len(info["ego_state"]) == len(dynadreamer.STATE_NAMES)


@pytest.mark.parametrize(
    "action, message",
    [
        ([float("nan"), 0.0], "finite"),
        ([0.0, float("inf")], "finite"),
        ([0.0, 1.5], "steer"),
        ([0.0, 0.0, 0.0], "shape"),
        ([[0.0, 0.0]], "shape"),
    ],
)
def test_bad_actions_raise_value_error_and_keep_the_episode(action, message):
    env = DrivingEnv("urban")
    env.reset(seed=5)
    before = env.step([0.2, 0.0])[4]["step"]
    with pytest.raises(ValueError, match=message):
        env.step(action)
    assert env.step([0.2, 0.0])[4]["step"] == before + 1


def test_bad_vehicles_and_specs_raise_value_error_naming_the_problem():
    env = DrivingEnv("urban")
    with pytest.raises(ValueError, match="Batmobile"):
        env.reset(seed=0, options={"vehicle": "Batmobile"})
    with pytest.raises(ValueError, match="tyre_grip"):
        env.reset(seed=0, options={"vehicle": {"tyre_grip": 1.0}})
    with pytest.raises(ValueError, match="colour"):
        env.reset(seed=0, options={"colour": "red"})
    with pytest.raises(ValueError, match="reset"):
        DrivingEnv("urban").step([0.0, 0.0])
    with pytest.raises(ValueError, match="bev_size"):
        DrivingEnv("urban", bev_size=96)
    with pytest.raises(ValueError, match="mars"):
        DrivingEnv("mars")


def test_a_spec_dict_drives_a_custom_vehicle():
    spec = DrivingEnv.vehicle_spec("Model3")
    spec["name"] = "Model3-heavy"
    spec["mass"] = spec["mass"] * 1.5
    env = DrivingEnv("urban")
    _, info = env.reset(seed=0, options={"vehicle": spec, "randomise": False})
    assert info["vehicle"] == "Model3-heavy"
    assert math.isclose(info["theta"]["m"], spec["mass"], rel_tol=1e-9)
    bad = dict(spec, mass=-1.0)
    with pytest.raises(ValueError, match="mass"):
        env.reset(seed=0, options={"vehicle": bad})


def test_vector_env_steps():
    envs = gym.make_vec("DynaDreamer/Urban-v0", num_envs=4, vectorization_mode="sync")
    obs, infos = envs.reset(seed=0)
    assert obs.shape == (4, 64, 64, 3)
    for _ in range(20):
        obs, rewards, terminated, truncated, infos = envs.step(envs.action_space.sample())
    assert rewards.shape == (4,) and terminated.shape == (4,)
    # Each sub-environment drew its own episode.
    assert len({bytes(o) for o in obs}) == 4
    envs.close()
