"""abnet/Driving-v0 at full throttle with and without the safety filter of each episode.

    python experiments/driving_filter.py --episodes 10

Every episode (seeds 0..episodes-1) drives straight at full acceleration; the filter is
``driving_filter`` (the parked car and both road edges), rebuilt after every reset.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import abnet.envs  # noqa: F401  (registers the ids)
from abnet.envs import SafetyFilterWrapper, driving_filter


def main() -> None:
    """Print collisions, departures, passes and interventions per arm."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=10)
    args = parser.parse_args()
    for filtered in (False, True):
        env = gym.make("abnet/Driving-v0")
        if filtered:
            env = SafetyFilterWrapper(env, driving_filter)
        crash = off = passed = steps = interventions = relaxed = 0
        low = np.inf
        for episode in range(args.episodes):
            env.reset(seed=episode)
            while True:
                _, _, done, cut, info = env.step(np.array([3.0, 0.0], dtype=np.float32))
                steps += 1
                low = min(low, float(info["min_barrier"].min()))
                if filtered:
                    interventions += info["safety_filter"]["intervened"]
                    relaxed += info["safety_filter"]["relaxed"]
                if done or cut:
                    crash += info["collision"]
                    off += info["off_road"]
                    passed += info["goal_reached"]
                    break
        print(f"filter {'on ' if filtered else 'off'}: {args.episodes} episodes, {crash} "
              f"collisions, {off} off the road, {passed} passed the car, min b {low:.3g}, "
              f"{interventions} of {steps} steps filtered, {relaxed} relaxed")


if __name__ == "__main__":
    main()
