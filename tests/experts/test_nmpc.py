import pytest
import torch

from abnet.envs.driving import DrivingEnv, Obstacle, Scenario, driving_metrics


def test_nmpc_passes_obstacle_by_steering():
    pytest.importorskip("casadi")
    from abnet.experts._nmpc import NMPCExpert

    env = DrivingEnv()
    x, sc = env.reset(1, seed=5)
    ob = sc.obstacle
    # obstacle nearly on the ego's path, 22 m ahead: braking alone is not an option
    ob = Obstacle(torch.tensor([22.0]), torch.tensor([0.2]), ob.radius, ob.size, ob.color)
    env.scenario = Scenario(sc.road, ob, sc.appearance)
    x[:, 1] = 0.0
    expert = NMPCExpert(env.config)
    ok = []

    def policy(z, t):
        u, info = expert(z, env.scenario)
        ok.append(bool(info.success[0]))
        return u

    states, controls, lows = env.rollout(x, policy, 45)
    m = driving_metrics(states, lows, ob)
    assert m.crash.tolist() == [False]
    assert m.passed.tolist() == [True]
    assert float(states[:, 0, 3].min()) > 0.5 * env.config.target_speed  # did not stop
    assert float(states[:, 0, 1].abs().max()) > 1.5  # steered around
    half = 0.5 * env.config.lane_width
    assert float(states[:, 0, 1].abs().max()) < half  # stayed on the road
    assert sum(ok) >= 0.9 * len(ok)


def test_nmpc_errors():
    pytest.importorskip("casadi")
    from abnet.experts._nmpc import NMPCConfig, NMPCExpert

    with pytest.raises(ValueError, match="horizon must be >= 2"):
        NMPCConfig(horizon=1)
    env = DrivingEnv()
    x, sc = env.reset(2, seed=0)
    expert = NMPCExpert(env.config, NMPCConfig(horizon=5))
    with pytest.raises(ValueError, match=r"x must have shape \(N, 5\)"):
        expert(x[:, :4], sc)
    with pytest.raises(ValueError, match="scenario must have N=3 runs"):
        expert(torch.zeros(3, 5), sc)
