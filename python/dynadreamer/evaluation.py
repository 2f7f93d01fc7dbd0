"""The paper's evaluation protocol (Section VI-B) for any Python driver.

The same episodes and counts as the Rust ``dynadreamer eval``: condition S1 drives randomised
vehicles of the 17-variant training pool, S2 the Fusorosa, S3 the Microlino; episode ``i`` of a
condition is the episode of seed ``seed + i``; the rates, the reward and the tracking figures are
counted by the simulator's own tally (``core::metrics::driving``). The result is one condition of
``eval.json`` (the world-model figures null), and ``eval_report`` puts conditions together into
the file that ``dynadreamer tables`` reads.
"""

from __future__ import annotations

import json
from typing import Any, Callable

import numpy as np

from . import _native
from .envs import DrivingEnv

__all__ = ["CONDITIONS", "DEFAULT_SEED", "VALIDATION_SEED", "evaluate", "eval_report"]

CONDITIONS = ("S1", "S2", "S3")
# The Rust eval's seeds: test episodes from 1,000,000, validation (checkpoint choice) from
# 3,000,000.
DEFAULT_SEED = 1_000_000
VALIDATION_SEED = 3_000_000


def evaluate(
    act: Callable[[Any], np.ndarray],
    condition: str,
    episodes: int = 100,
    seed: int = DEFAULT_SEED,
    env: DrivingEnv | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Drives ``episodes`` episodes of ``condition`` with ``act(observation) -> action`` and
    returns the condition's figures, the fields of one ``eval.json`` condition.

    ``env`` defaults to the urban BEV env at 64 px; pass one to evaluate another scenario,
    size or observation."""
    vehicle, randomise = _native.Simulator.condition_vehicle(condition)
    env = env or DrivingEnv("urban", 64)
    sim = env._sim
    sim.begin_tally(episodes)
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode, options={"vehicle": vehicle, "randomise": randomise})
        while True:
            obs, _, terminated, truncated, _ = env.step(act(obs))
            if terminated or truncated:
                break
        _, end = sim.tally_progress()
        if log is not None:
            log(f"eval {condition}: episode {episode + 1}/{episodes} {end}")
    return json.loads(sim.tally_json())


def eval_report(
    variant: str, scenario: str, env_steps: int, seed: int, conditions: dict[str, dict[str, Any]]
) -> dict[str, Any]:
    """The ``eval.json`` of a run: its method, scenario, training env steps, evaluation seed and
    the figures of each condition."""
    return {
        "variant": variant,
        "scenario": scenario,
        "env_steps": int(env_steps),
        "seed": int(seed),
        "conditions": conditions,
    }
