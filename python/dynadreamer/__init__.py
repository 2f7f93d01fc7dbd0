"""The DynaDreamer driving simulator as Gymnasium environments.

>>> import gymnasium as gym, dynadreamer
>>> env = gym.make("DynaDreamer/Urban-v0")
>>> obs, info = env.reset(seed=0)
"""

from gymnasium.envs.registration import register, registry

from .envs import REWARD_TERMS, STATE_NAMES, THETA_NAMES, DrivingEnv

__all__ = ["DrivingEnv", "REWARD_TERMS", "STATE_NAMES", "THETA_NAMES", "ENV_IDS"]

ENV_IDS = ("DynaDreamer/Urban-v0", "DynaDreamer/Highway-v0")

for _id, _scenario in zip(ENV_IDS, ("urban", "highway")):
    if _id not in registry:
        # The simulator truncates at its own 500-step limit; no TimeLimit wrapper on top.
        register(id=_id, entry_point="dynadreamer.envs:DrivingEnv", kwargs={"scenario": _scenario})
