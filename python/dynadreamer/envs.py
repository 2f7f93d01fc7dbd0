"""Gymnasium environments over the DynaDreamer simulator (``dynadreamer._native``).

``DynaDreamer/Urban-v0`` and ``DynaDreamer/Highway-v0`` are the paper's two scenarios: a
CarDreamer-style bird's-eye view, IDM/MOBIL traffic, a 19-vehicle fleet with randomised
ground-truth chassis parameters θ*, the paper's reward and terminations, and a 500-step limit.
"""

from __future__ import annotations

import json
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import _native

__all__ = ["DrivingEnv", "STATE_NAMES", "REWARD_TERMS", "THETA_NAMES"]

STATE_NAMES = tuple(_native.STATE_NAMES)
# Bounds of the dict observation's vectors, well beyond anything a chassis reaches (the values are
# clipped to them so that every observation lies in the space): x_t in m/s, m/s², rad/s, rad/s²;
# the route features in their own units (a lateral deviation past 1 ends the episode).
EGO_BOUND = np.array([100.0, 100.0, 100.0, 100.0, 20.0, 200.0], dtype=np.float32)
ROUTE_BOUND = np.array([4.0, np.pi, 5.0, 20.0, 10.0, 10.0, 10.0, 1.5], dtype=np.float32)
REWARD_TERMS = tuple(_native.REWARD_TERMS)
THETA_NAMES = tuple(_native.THETA_NAMES)


class DrivingEnv(gym.Env):
    """One driving episode at a time.

    - Action: ``Box(-1, 1, (2,), float32)``, [throttle (+) / brake (−), steer (+ left)].
    - Observation: the BEV as ``uint8`` (H, W, 3), H = W = ``bev_size`` (64 or 128); with
      ``observation="dict"`` a dict of ``bev``, ``ego`` (x_t = vx, vy, ax, ay, ω, ω̇ in SI units)
      and ``route`` (the route-relative state: lateral deviation / 2.5 m, heading error, speed /
      v_des, yaw rate, the route's curvature × 10 m at 10, 20 and 30 m ahead, road-wheel angle /
      δ_max), each clipped to the bounds of its ``Box``.
    - ``terminated``: a collision, leaving the lane or arriving; ``truncated``: the 500-step
      limit. ``info["end"]`` names the event.
    - ``reset(seed=s)`` drives the episode the Rust ``rollout --seed s`` drives; a reset without
      a seed takes the next episode seed (s + 1, s + 2, ... as ``rollout --episodes``).
    - ``options={"vehicle": ...}``: a fleet vehicle's name, ``"train-pool"`` (the paper's 17
      randomised training variants, the default), ``"zero-shot"`` (Fusorosa or Microlino),
      ``"scaled-pool"``, or a vehicle spec as a dict (the fields of ``dynadreamer fleet
      --json``); ``options={"randomise": False}`` keeps the nominal chassis.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        scenario: str = "urban",
        bev_size: int = 64,
        observation: str = "bev",
        render_mode: str | None = None,
    ):
        if observation not in ("bev", "dict"):
            raise ValueError(f"observation must be 'bev' or 'dict', got {observation!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self._sim = _native.Simulator(scenario, bev_size)
        self.scenario = scenario
        self.bev_size = bev_size
        self.observation = observation
        self.render_mode = render_mode
        self._shape = (bev_size, bev_size, 3)
        bev_space = spaces.Box(0, 255, self._shape, np.uint8)
        if observation == "dict":
            self.observation_space = spaces.Dict(
                {
                    "bev": bev_space,
                    "ego": spaces.Box(-EGO_BOUND, EGO_BOUND, dtype=np.float32),
                    "route": spaces.Box(-ROUTE_BOUND, ROUTE_BOUND, dtype=np.float32),
                }
            )
        else:
            self.observation_space = bev_space
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._next_seed: int | None = None
        self._frame: np.ndarray | None = None

    def _observe(self, bev: bytearray, info: dict[str, Any]):
        self._frame = np.frombuffer(bev, dtype=np.uint8).reshape(self._shape)
        if self.observation == "bev":
            return self._frame
        return {
            "bev": self._frame,
            "ego": np.clip(np.asarray(info["ego_state"], dtype=np.float32), -EGO_BOUND, EGO_BOUND),
            "route": np.clip(
                np.asarray(self._sim.route_features(), dtype=np.float32), -ROUTE_BOUND, ROUTE_BOUND
            ),
        }

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            episode_seed = int(seed)
        elif self._next_seed is not None:
            episode_seed = self._next_seed
        else:
            episode_seed = int(self.np_random.integers(0, 2**63))
        if episode_seed < 0:
            raise ValueError(f"seed must be ≥ 0, got {episode_seed}")
        self._next_seed = episode_seed + 1
        options = dict(options or {})
        vehicle = options.pop("vehicle", "train-pool")
        randomise = bool(options.pop("randomise", True))
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; known: vehicle, randomise")
        if isinstance(vehicle, dict):
            bev, info = self._sim.reset(episode_seed, spec_json=json.dumps(vehicle), randomise=randomise)
        elif isinstance(vehicle, str):
            bev, info = self._sim.reset(episode_seed, vehicle=vehicle, randomise=randomise)
        else:
            raise ValueError(f"options['vehicle'] must be a name or a spec dict, got {type(vehicle).__name__}")
        info["seed"] = episode_seed
        return self._observe(bev, info), info

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (2,):
            raise ValueError(f"action must have shape (2,), got {action.shape}")
        bev, reward, terminated, truncated, info = self._sim.step(action.tolist())
        return self._observe(bev, info), reward, terminated, truncated, info

    def render(self):
        if self.render_mode == "rgb_array":
            return None if self._frame is None else self._frame.copy()
        return None

    def expert_action(self) -> np.ndarray:
        """The privileged expert's action here (it reads route, traffic and the exact chassis).

        float64, so that stepping with it is exactly the step ``dynadreamer rollout`` takes."""
        return np.asarray(self._sim.expert_action(), dtype=np.float64)

    def trajectory_hash(self) -> str:
        """The hash of this episode's steps; ``dynadreamer rollout`` prints the same one."""
        return self._sim.trajectory_hash()

    @staticmethod
    def vehicles() -> list[str]:
        """The fleet's vehicle names."""
        return list(_native.Simulator.vehicles())

    @staticmethod
    def vehicle_spec(name: str) -> dict[str, Any]:
        """A fleet vehicle's spec as a dict: edit it and pass it as ``options["vehicle"]``."""
        return json.loads(_native.Simulator.spec_json(name))
