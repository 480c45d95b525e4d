"""A Stable-Baselines3 agent trained through SafetyFilterWrapper (skipped without SB3)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402

import abnet.envs  # noqa: E402, F401  (registers abnet/Robot2D-v0)
from abnet.cbf import SafetyFilter  # noqa: E402
from abnet.envs import SafetyFilterWrapper  # noqa: E402

# 10 m before the obstacle's edge at 4 m/s, heading at its centre: an untrained agent's
# noisy actions reach the obstacle within a few dozen steps unless something stops it
START = (24.0, 15.0, 0.0, 4.0)
STEPS = 256


@pytest.fixture(autouse=True)
def _one_thread():
    # PPO's small networks run faster on one thread, much faster on a busy machine
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


class Record(BaseCallback):
    def __init__(self) -> None:
        super().__init__()
        self.infos: list[dict] = []

    def _on_step(self) -> bool:
        self.infos.extend(self.locals["infos"])
        return True


def _train(filtered: bool) -> list[dict]:
    def make() -> gym.Env:
        env = gym.make("abnet/Robot2D-v0", start=START)
        if filtered:
            env = SafetyFilterWrapper(env, SafetyFilter.from_env(env.unwrapped.env))
        return env

    venv = make_vec_env(make, n_envs=2, seed=0)
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=1, seed=0,
                device="cpu")
    record = Record()
    model.learn(STEPS, callback=record)
    venv.close()
    return record.infos


def test_ppo_through_the_filter_never_collides():
    infos = _train(filtered=True)
    assert len(infos) >= STEPS
    assert all("safety_filter" in info for info in infos)
    assert not any(info["collision"] for info in infos)
    low = min(float(np.min(info["min_barrier"])) for info in infos)
    assert low >= 0.0
    sf = [info["safety_filter"] for info in infos]
    assert any(s["intervened"] for s in sf)  # the filter had something to do
    assert all(s["feasible"] and not s["relaxed"] and not s["fallback"] for s in sf)
    for s in sf:  # the applied control stays in the box and meets eq. (8) at the sample
        assert np.all(np.abs(s["u"]) <= np.array([2.0, 5.0]) + 1e-9)
        assert np.all(s["margin"] >= -1e-9)


def test_the_same_agent_without_the_filter_collides():
    infos = _train(filtered=False)
    assert not any("safety_filter" in info for info in infos)
    assert sum(info["collision"] for info in infos) > 0
