import pytest
import torch

from abnet.envs.driving import (
    DrivingConfig,
    DrivingEnv,
    DrivingSimulator,
    Scenario,
    driving_metrics,
)


def test_reset_distribution_and_determinism():
    env = DrivingEnv()
    x, sc = env.reset(200, seed=3)
    assert isinstance(env, DrivingSimulator)
    assert x.shape == (200, 5)
    ad0 = sc.obstacle.d0.abs()
    assert float(ad0.min()) >= 0.1 and float(ad0.max()) <= 1.5
    assert bool((sc.obstacle.d0 > 0).any()) and bool((sc.obstacle.d0 < 0).any())
    assert float(x[:, 1].abs().max()) <= 0.5
    gap = sc.obstacle.s0 - x[:, 0]
    assert float(gap.min()) >= 20.0 and float(gap.max()) <= 40.0
    assert len({tuple(v.tolist()) for v in sc.obstacle.size}) == 3  # sedan, SUV, van
    x2, sc2 = DrivingEnv().reset(200, seed=3)
    assert torch.equal(x, x2)
    assert all(
        torch.equal(a, b)
        for a, b in zip(sc.to_dict().values(), sc2.to_dict().values(), strict=True)
    )


def test_scenario_roundtrip_and_index():
    env = DrivingEnv()
    _, sc = env.reset(3, seed=1)
    back = Scenario.from_dict(sc.to_dict())
    assert torch.equal(back.obstacle.s0, sc.obstacle.s0)
    one = sc.index(1)
    assert one.num_runs == 1 and float(one.obstacle.d0[0]) == float(sc.obstacle.d0[1])
    both = Scenario.concat([sc.index(0), sc.index(2)])
    assert torch.equal(both.road.kappa, sc.road.kappa[[0, 2]])


def test_step_info_and_crash_by_substeps():
    cfg = DrivingConfig(dt=1.0, substeps=10)
    env = DrivingEnv(cfg)
    x, sc = env.reset(1, seed=0)
    x = torch.tensor([[float(sc.obstacle.s0[0]) - 4.0, float(sc.obstacle.d0[0]), 0.0, 10.0, 0.0]])
    # make the road straight so the ego drives straight through the obstacle centre
    env.scenario = Scenario(type(sc.road).straight(1), sc.obstacle, sc.appearance)
    x1, info = env.step(x, torch.zeros(1, 2))
    assert info.barrier.shape == (1, 1) and info.min_barrier.shape == (1, 1)
    assert float(info.barrier[0, 0]) > 0 > float(info.min_barrier[0, 0])
    coarse = DrivingEnv(DrivingConfig(dt=1.0, substeps=1))
    coarse.scenario = env.scenario
    _, info1 = coarse.step(x, torch.zeros(1, 2))
    assert float(info1.min_barrier[0, 0]) > 0  # missed without substeps
    m = driving_metrics(torch.stack([x, x1]), info.min_barrier[None], sc.obstacle)
    assert m.crash.tolist() == [True] and m.passed.tolist() == [False]


def test_metrics_pass_and_rates():
    env = DrivingEnv()
    x, sc = env.reset(2, seed=0)
    # run 0 swerves far to the side, run 1 stops: only run 0 passes.
    states = x[None].repeat(61, 1, 1)
    t = torch.arange(61, dtype=torch.float32)
    states[:, 0, 0] = 1.0 * t
    states[:, 0, 1] = 3.5
    lows = torch.full((60, 2, 1), 5.0)
    m = driving_metrics(states, lows, sc.obstacle)
    assert m.passed.tolist() == [True, False]
    assert m.pass_rate == 0.5 and m.crash_rate == 0.0
    with pytest.raises(ValueError, match=r"states must have shape \(T\+1, N, 5\)"):
        driving_metrics(states[0], lows, sc.obstacle)
    with pytest.raises(ValueError, match="min_barriers must have shape"):
        driving_metrics(states, lows[:5], sc.obstacle)


def test_env_errors():
    env = DrivingEnv()
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(torch.zeros(1, 5), torch.zeros(1, 2))
    with pytest.raises(ValueError, match="num_runs must be a positive int"):
        env.reset(0, seed=0)
    env.reset(2, seed=0)
    with pytest.raises(ValueError, match=r"x must have shape \(2, 5\)"):
        env.step(torch.zeros(3, 5), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="dt must be positive"):
        DrivingConfig(dt=0.0)


def test_rollout_shapes():
    env = DrivingEnv()
    x, _ = env.reset(3, seed=0)
    s, u, b = env.rollout(x, lambda z, t: torch.zeros(3, 2), 4)
    assert s.shape == (5, 3, 5) and u.shape == (4, 3, 2) and b.shape == (4, 3, 1)
