"""Train a PPO agent on abnet/Robot2D-v0 with and without the safety filter; count crashes.

    pip install 'abnet[rl]'
    python examples/safe_rl.py                 # about a minute on one core
    python examples/safe_rl.py --steps 100000  # an agent that learns the task (minutes)

The filter (the HOCBF-QP nearest to the agent's action) sits between agent and env: the env
only ever gets filtered controls. A crash: b = |p - c|² - R² < 0 (``info["collision"]``).
"""

import argparse

import gymnasium as gym
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

import abnet.envs  # noqa: F401  (registers abnet/Robot2D-v0)
from abnet.cbf import SafetyFilter
from abnet.envs import SafetyFilterWrapper


def make_env(shield: SafetyFilter | None) -> gym.Env:
    """The Gymnasium env, behind the safety filter or not (each wrapper copies the filter)."""
    env = gym.make("abnet/Robot2D-v0")
    return env if shield is None else SafetyFilterWrapper(env, shield)


class Counts(BaseCallback):
    """Crashes and filter interventions over all training steps."""

    def __init__(self) -> None:
        super().__init__()
        self.crashes = self.interventions = 0

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            self.crashes += info["collision"]
            self.interventions += info.get("safety_filter", {}).get("intervened", False)
        return True


def test(model: PPO, shield: SafetyFilter | None, episodes: int) -> tuple[int, float]:
    """Crashes and mean return over episodes on seeds 10000.. (never used in training)."""
    env, crashes, total = make_env(shield), 0, 0.0
    for k in range(episodes):
        (obs, _), done = env.reset(seed=10_000 + k), False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = env.step(action)
            total, done = total + reward, terminated or truncated
        crashes += info["collision"]
    return crashes, total / episodes


def main() -> None:
    """Train and test one agent without the filter and one through it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10_000, help="training steps per agent")
    parser.add_argument("--episodes", type=int, default=20, help="test episodes per agent")
    args = parser.parse_args()
    torch.set_num_threads(1)  # small networks: one thread is fastest
    robot = gym.make("abnet/Robot2D-v0").unwrapped.env  # its dynamics, obstacle, control box
    for shield in (None, SafetyFilter.from_env(robot, penalties=1.0, trace=True)):
        venv = make_vec_env(lambda s=shield: make_env(s), n_envs=8, seed=0)
        model = PPO("MlpPolicy", venv, n_steps=256, batch_size=256, seed=0, device="cpu")
        counts = Counts()
        model.learn(args.steps, callback=counts)
        crashes, ret = test(model, shield, args.episodes)
        name = "without filter" if shield is None else "with filter   "
        print(f"{name}: {counts.crashes} crashes in {args.steps} training steps "
              f"({counts.interventions} interventions); test: {crashes}/{args.episodes} "
              f"crashes, mean return {ret:.1f} m")


if __name__ == "__main__":
    main()
