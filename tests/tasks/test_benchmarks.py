"""The paper's benchmarks: table rows, the paper's numbers, full and quick plans."""

import re

import pytest
import torch

from abnet.reproduce import reproduce
from abnet.tasks import (
    BENCHMARKS,
    PAPER_TABLES,
    TABLE_ROWS,
    DrivingPlan,
    ReproducePlan,
    StressTest,
    driving_plan,
    plan_for,
)


def test_plans():
    full, quick = plan_for("robot2d", False), plan_for("robot2d", True)
    assert full.trajectories == 100 and full.epochs == 20 and full.runs == 100
    assert full.heads["ABNet-100"] == 100 and full.heads["BNet"] == 1
    assert quick.epochs < full.epochs and quick.trajectories < full.trajectories
    assert plan_for("manipulator", False).trajectories == 1000
    # the authors' batches at full scale (their training scripts); the reduced plans keep 64
    assert full.batch_size == 64 and plan_for("manipulator", False).batch_size == 128
    assert quick.batch_size == 64 and plan_for("manipulator", True).batch_size == 64
    assert [r[0] for r in TABLE_ROWS] == list(PAPER_TABLES["robot2d"])
    # only the full manipulator plan trains ABNet-100 alone on all the cores, with fused Adam;
    # the other plans keep the settings their recorded tables were made with
    big = plan_for("manipulator", False)
    new_torch = tuple(int(v) for v in torch.__version__.split(".")[:2]) >= (2, 4)
    assert big.solo == ("ABNet-100",) and big.fused_adam == new_torch  # (fused on CPU: 2.4)
    for plan in (full, quick, plan_for("manipulator", True)):
        assert plan.solo == () and not plan.fused_adam


def test_the_robot_plans_stress_test_and_its_checks():
    from abnet.reproduce._api import reduced

    # both 2D-robot plans grow the obstacle (same centre, radius 8); the manipulator's: none
    for quick in (False, True):
        stress = plan_for("robot2d", quick).stress
        assert stress.name == "obstacle radius 6 -> 8" and stress.noise is None
        assert stress.env == {"obstacles": ((40.0, 15.0, 8.0),)}
        assert plan_for("manipulator", quick).stress is None
    # a test setting, not a reduction of the paper's
    assert not any("stress" in note for note in reduced(plan_for("robot2d", False),
                                                        plan_for("robot2d", True)))
    assert StressTest("s", goal=[3], start=(5, 15, 0, 2)).goal == (3.0,)
    with pytest.raises(ValueError, match="name must be a non-empty str"):
        StressTest(" ")
    with pytest.raises(ValueError, match=r"noise must be a finite number >= 0 or None, got -1"):
        StressTest("s", noise=-1)
    with pytest.raises(ValueError, match="goal must be a non-empty sequence of finite"):
        StressTest("s", goal=[float("nan")])
    with pytest.raises(ValueError, match="env must be a dict"):
        StressTest("s", env=[("obstacles", ())])


def test_driving_plans():
    full, quick = driving_plan(False), driving_plan(True)
    assert (full.episodes, full.steps, full.epochs) == (200, 100, 5)
    assert (full.seq_len, full.batch_size) == (32, 4)
    assert quick.batch_size == 2  # twice the optimiser steps of batch 4 on 60 episodes
    assert full.runs == quick.runs == 100  # 100 closed-loop runs per table, --quick too
    assert full.eval_steps == quick.eval_steps == 100
    assert quick.episodes >= 60 and quick.steps == 100
    assert quick.epochs <= full.epochs and quick.episodes < full.episodes
    assert full.members["abnet"] == 10 and full.members["abnet-sc"] == 20
    with pytest.raises(ValueError, match="runs must be a positive int, got 0"):
        DrivingPlan(runs=0)
    with pytest.raises(ValueError, match=r"members names unknown kind\(s\) \['e2e'\]"):
        DrivingPlan(members={"e2e": 2})
    with pytest.raises(ValueError, match=r"options names unknown kind\(s\) \['bnets'\]"):
        DrivingPlan(options={"bnets": {}})
    with pytest.raises(TypeError, match="plan must be a DrivingPlan for driving, got dict"):
        reproduce("driving", plan={"runs": 3})


def test_every_plan_tests_every_row_with_one_draw_per_step_unless_asked():
    from dataclasses import replace

    from abnet.reproduce._api import reduced

    plans = [plan_for(task, quick) for task in ("robot2d", "manipulator")
             for quick in (False, True)] + [driving_plan(False), driving_plan(True)]
    assert all(plan.noise_draws == "shared" for plan in plans)
    robot = plan_for("robot2d", False)
    per = replace(robot, noise_draws="per-member")
    assert per.noise_draws == "per-member"
    assert reduced(robot, per) == []  # a test setting, not a reduction of the paper's
    for bad in ("per member", "paper", None, True):
        with pytest.raises(ValueError, match=r"noise_draws must be 'shared' \(one draw per "
                           r"step for the whole model\) or 'per-member' \(one draw per member, "
                           r"the paper's protocol\), got " + repr(bad)):
            replace(robot, noise_draws=bad)
        with pytest.raises(ValueError, match="noise_draws must be 'shared'"):
            DrivingPlan(noise_draws=bad)
    with pytest.raises(ValueError, match="noise_draws must be 'shared'"):
        ReproducePlan(trajectories=1, test_trajectories=1, epochs=1, runs=1, heads={},
                      scalable_heads=(), noise_draws="each")


def test_the_driving_plans_noise_spread_test():
    from abnet.reproduce._api import reduced

    full, quick = driving_plan(False), driving_plan(True)
    assert full.spread == (10, 10) and quick.spread == (5, 4)
    assert "spread (10, 10) -> (5, 4)" in reduced(full, quick)
    assert DrivingPlan(spread=(0, 0)).spread == (0, 0)  # not measured
    assert DrivingPlan(spread=(1, 2)).spread == (1, 2)
    for bad in ((10, 1), (0, 10), (10, 0), [10, 10], (10,), (2.0, 2), (True, 2), 0):
        with pytest.raises(ValueError, match=r"spread must be a tuple \(scenarios >= 1, repeats "
                           r">= 2\), or \(0, 0\) for no noise-spread test, got "
                           + re.escape(repr(bad))):
            DrivingPlan(spread=bad)


def test_every_benchmark_orders_its_rows_for_training_and_has_the_papers_numbers():
    assert set(BENCHMARKS) == {"robot2d", "manipulator", "driving"}
    for name, bench in BENCHMARKS.items():
        assert sorted(bench.train_order) == sorted(bench.rows), name
        assert bench.plan(True) != bench.plan(False), name
    assert set(BENCHMARKS["robot2d"].paper) == set(BENCHMARKS["robot2d"].rows)
    assert set(BENCHMARKS["driving"].paper) == {"table3", "table4"}
