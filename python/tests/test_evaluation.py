"""The evaluation protocol for Python drivers: the conditions' vehicles, and the simulator's
tally against the same figures counted in Python over the same steps."""

import json

import numpy as np
import pytest

from dynadreamer import DrivingEnv, _native
from dynadreamer.evaluation import eval_report, evaluate


def test_conditions_name_the_rust_protocols_vehicles():
    assert _native.Simulator.condition_vehicle("S1") == ("train-pool", True)
    assert _native.Simulator.condition_vehicle("S2") == ("Fusorosa", True)
    assert _native.Simulator.condition_vehicle("S3") == ("Microlino", True)
    with pytest.raises(ValueError, match="unknown condition `S9`"):
        _native.Simulator.condition_vehicle("S9")


def test_the_tally_equals_counting_the_same_steps_by_hand():
    env = DrivingEnv("urban", 64)
    seen = {"ends": [], "rewards": [], "speeds": [], "vehicles": []}
    total = [0.0]

    def act(obs):
        return env.expert_action()

    # Count the same steps from the outside by wrapping step.
    step = env.step

    def counted_step(action):
        obs, reward, terminated, truncated, info = step(action)
        total[0] += reward
        seen["speeds"].append(info["speed"])
        if terminated or truncated:
            seen["ends"].append(info["end"])
            seen["rewards"].append(total[0])
            seen["vehicles"].append(info["vehicle"])
            total[0] = 0.0
        return obs, reward, terminated, truncated, info

    env.step = counted_step
    lines = []
    m = evaluate(act, "S3", episodes=2, seed=5, env=env, log=lines.append)
    assert m["episodes"] == 2 and len(seen["ends"]) == 2 and len(lines) == 2
    assert seen["vehicles"] == ["Microlino", "Microlino"]
    assert m["success"] == pytest.approx(seen["ends"].count("arrival") / 2)
    assert m["success"] + m["collision"] + m["out_of_lane"] + m["timeout"] == pytest.approx(1.0)
    assert m["reward"] == pytest.approx(np.mean(seen["rewards"]), rel=1e-9)
    assert m["speed"] == pytest.approx(np.mean(seen["speeds"]), rel=1e-9)
    assert lines[0].startswith(f"eval S3: episode 1/2 {seen['ends'][0]}")
    # No world model: its figures are null, as in a Rust eval.json that could not measure them.
    assert m["psnr"] is None and m["state_mae"]["h5"] is None


def test_a_report_has_the_shape_dynadreamer_tables_reads():
    conditions = {"S2": {"episodes": 1, "success": 1.0}}
    report = eval_report("sac", "urban", 28000, 1_000_000, conditions)
    assert json.loads(json.dumps(report)) == {
        "variant": "sac",
        "scenario": "urban",
        "env_steps": 28000,
        "seed": 1_000_000,
        "conditions": conditions,
    }


def test_a_tally_needs_episodes():
    env = DrivingEnv("urban", 64)
    with pytest.raises(ValueError, match="at least one episode"):
        env._sim.begin_tally(0)
    with pytest.raises(ValueError, match="no tally begun"):
        env._sim.tally_json()
