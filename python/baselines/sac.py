"""The paper's SAC baseline: Stable-Baselines3 SAC with its CNN policy on the 64 px BEV, urban.

Trains on ``DynaDreamer/Urban-v0`` (randomised vehicles of the 17-variant training pool, the
episodes of seeds ``seed``, ``seed + 1``, ...) for ``--steps`` env steps, checkpointing the model
and its replay buffer every ``--checkpoint-every`` steps so that a killed run resumes where its
last checkpoint stood (run the same command again). Then it evaluates the final policy's mean
action with the protocol of ``dynadreamer eval`` (``dynadreamer.evaluation``: the same
conditions, episode seeds and counts) and writes, into ``--out``:

- ``eval.json``: the paper's metric groups per condition, the shape ``dynadreamer tables`` reads;
- ``config.json``: the hyperparameters, the budget and the library versions;
- ``metrics.jsonl``: one line per training episode (env steps, return, length, end).

Needs ``pip install ./python stable-baselines3`` (torch comes with it); CI does not run it.

    python python/baselines/sac.py --out runs/sac-cpu --steps 28000
    dynadreamer tables --runs runs/sac-cpu runs/dd-cpu
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

import gymnasium as gym
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

import dynadreamer  # noqa: F401  (registers DynaDreamer/Urban-v0)
from dynadreamer.envs import DrivingEnv
from dynadreamer.evaluation import CONDITIONS, DEFAULT_SEED, eval_report, evaluate


def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class Checkpoints(BaseCallback):
    """Logs every training episode to ``metrics.jsonl`` and saves the model and its replay
    buffer every ``every`` env steps (written beside, then renamed, so a kill mid-save leaves
    the previous checkpoint whole)."""

    def __init__(self, out: Path, every: int):
        super().__init__()
        self.out, self.every = out, every
        self.episode_return, self.episode_length = 0.0, 0

    def _on_step(self) -> bool:
        self.episode_return += float(self.locals["rewards"][0])
        self.episode_length += 1
        if self.locals["dones"][0]:
            info = self.locals["infos"][0]
            line = {
                "env_steps": self.num_timesteps,
                "return": self.episode_return,
                "length": self.episode_length,
                "end": info.get("end"),
                "vehicle": info.get("vehicle"),
            }
            with open(self.out / "metrics.jsonl", "a") as f:
                f.write(json.dumps(line) + "\n")
            self.episode_return, self.episode_length = 0.0, 0
        if self.num_timesteps % self.every == 0:
            save(self.model, self.out)
        return True


def save(model: SAC, out: Path) -> None:
    """Writes the checkpoint beside the last one, then swaps them."""
    fresh, current, previous = out / "checkpoint.new", out / "checkpoint", out / "checkpoint.prev"
    for stale in (fresh, previous):
        shutil.rmtree(stale, ignore_errors=True)
    fresh.mkdir()
    model.save(fresh / "model.zip")
    model.save_replay_buffer(fresh / "replay.pkl")
    if current.exists():
        os.replace(current, previous)
    os.replace(fresh, current)
    shutil.rmtree(previous, ignore_errors=True)
    print(f"sac: checkpoint at {model.num_timesteps} env steps", file=sys.stderr)


def last_checkpoint(out: Path) -> Path | None:
    """The checkpoint to resume from; a kill between the two renames of `save` leaves only the
    previous one."""
    for name in ("checkpoint", "checkpoint.prev"):
        if (out / name / "replay.pkl").exists():
            return out / name
    return None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--steps", type=int, default=28_000, help="training env steps (the cpu preset's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--bev", type=int, default=64, choices=(64, 128))
    p.add_argument("--learning-starts", type=int, default=1_000)
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument(
        "--train-freq",
        type=int,
        default=4,
        help="env steps per gradient step (SB3's default is 1; 4 is the cpu preset's update ratio "
        "and what a 2-core CPU affords)",
    )
    p.add_argument("--checkpoint-every", type=int, default=4_000)
    p.add_argument("--episodes", type=int, default=100, help="evaluation episodes per condition")
    p.add_argument("--eval-seed", type=int, default=DEFAULT_SEED)
    p.add_argument("--conditions", default=",".join(CONDITIONS))
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = p.parse_args()

    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    env = gym.make("DynaDreamer/Urban-v0", bev_size=args.bev)
    config = {
        "method": "sac",
        "library": {
            "stable_baselines3": __import__("stable_baselines3").__version__,
            "torch": torch.__version__,
            "gymnasium": gym.__version__,
        },
        "env": "DynaDreamer/Urban-v0",
        "bev_size": args.bev,
        "vehicles": "train-pool, randomised",
        "env_steps": args.steps,
        "seed": args.seed,
        "policy": "CnnPolicy (NatureCNN features, separate for actor and critic)",
        "sac": {
            "buffer_size": args.steps,
            "learning_starts": args.learning_starts,
            "batch_size": args.batch_size,
            "learning_rate": 3e-4,
            "gamma": 0.99,
            "tau": 0.005,
            "train_freq": args.train_freq,
            "gradient_steps": 1,
            "ent_coef": "auto",
        },
        "threads": args.threads,
    }
    checkpoint = last_checkpoint(args.out)
    if checkpoint is not None:
        model = SAC.load(checkpoint / "model.zip", env=env, device="cpu")
        model.load_replay_buffer(checkpoint / "replay.pkl")
        print(f"sac: resumed at {model.num_timesteps} env steps", file=sys.stderr)
        # Lines logged after the checkpoint belong to steps that are trained again.
        log = args.out / "metrics.jsonl"
        if log.exists():
            kept = [l for l in log.read_text().splitlines() if json.loads(l)["env_steps"] <= model.num_timesteps]
            write_atomic(log, "".join(l + "\n" for l in kept))
    else:
        s = config["sac"]
        model = SAC(
            "CnnPolicy",
            env,
            buffer_size=s["buffer_size"],
            learning_starts=s["learning_starts"],
            batch_size=s["batch_size"],
            learning_rate=s["learning_rate"],
            gamma=s["gamma"],
            tau=s["tau"],
            train_freq=s["train_freq"],
            gradient_steps=s["gradient_steps"],
            ent_coef=s["ent_coef"],
            seed=args.seed,
            device="cpu",
        )
        (args.out / "metrics.jsonl").unlink(missing_ok=True)
    write_atomic(args.out / "config.json", json.dumps(config, indent=2) + "\n")

    started = time.time()
    left = args.steps - model.num_timesteps
    if left > 0:
        model.learn(
            total_timesteps=left,
            callback=Checkpoints(args.out, args.checkpoint_every),
            reset_num_timesteps=False,
            log_interval=None,
        )
        if model.num_timesteps % args.checkpoint_every:
            save(model, args.out)
    train_seconds = time.time() - started
    print(f"sac: trained to {model.num_timesteps} env steps ({train_seconds:.0f} s here)", file=sys.stderr)

    eval_env = DrivingEnv("urban", args.bev)
    act = lambda obs: model.predict(obs, deterministic=True)[0]  # noqa: E731
    log = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731
    conditions = {
        c: evaluate(act, c, args.episodes, args.eval_seed, env=eval_env, log=log)
        for c in args.conditions.split(",")
    }
    report = eval_report("sac", "urban", model.num_timesteps, args.eval_seed, conditions)
    write_atomic(args.out / "eval.json", json.dumps(report, indent=2) + "\n")
    for c, m in conditions.items():
        print(
            f"{c}: success {m['success']:.2f} collision {m['collision']:.2f} "
            f"out-of-lane {m['out_of_lane']:.2f} timeout {m['timeout']:.2f} reward {m['reward']:.0f}"
        )


if __name__ == "__main__":
    main()
