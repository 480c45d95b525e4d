"""A user's own task, end to end through the library: examples/own_task.py."""

import importlib.util
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from abnet.tasks import TASKS, Task, get_task, register_task
from abnet.train import load_policy, train

EXAMPLE = Path(__file__).parents[2] / "examples" / "own_task.py"


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("own_task", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_example_is_at_most_60_lines():
    assert len(EXAMPLE.read_text().splitlines()) <= 60


def test_the_nominal_controller_alone_would_hit_the_wall(example):
    env = example.WallStop()
    goals = torch.tensor([[9.8, 0.0], [9.0, 2.0]], dtype=torch.float64)
    def nominal(x, t):
        return example.pd_toward_goal(env, x, goals)

    _, _, low = env.rollout(env.initial_state(2), nominal, 80)
    assert (low.amin(0) < 0).all()  # without the HOCBF it crosses px = wall


def test_trained_models_of_the_example_are_safe_and_reach_the_goal(example, capsys):
    results = {model: m for model, _, m in example.main(epochs=3, trajectories=8, runs=10)}
    assert set(results) == {"bnet", "abnet"}
    for model, m in results.items():
        assert m.crash_rate == 0.0 and m.safety >= 0.0, model  # the HOCBF's guarantee
        assert m.goal_rate == 1.0, model
    out = capsys.readouterr().out
    assert "abnet: crash 0%" in out


def test_a_registered_task_round_trips_through_a_checkpoint(example, tmp_path):
    assert get_task("wall-stop") is example.TASK
    trained = train(example.TASK, "bnet", generate_trajectories=3, epochs=1, out=tmp_path,
                    progress=False)
    again = load_policy(tmp_path)
    assert again.task is example.TASK
    state = torch.zeros(4, 4, dtype=torch.float64)
    goal = torch.tensor([[9.0, 0.0]], dtype=torch.float64).expand(4, 2)
    torch.testing.assert_close(again.control(state, goal), trained.control(state, goal),
                               rtol=0, atol=0)


def test_register_task_refuses_another_task_under_a_taken_name(example):
    assert register_task(example.TASK) is example.TASK  # the same task again: harmless
    with pytest.raises(ValueError, match="a different task is already registered as 'robot2d'"):
        register_task(replace(TASKS["robot2d"], goal_tol=5.0))
    with pytest.raises(TypeError, match="task must be an abnet.tasks.Task, got dict"):
        register_task({"name": "x"})
    with pytest.raises(ValueError, match="must be registered first"):
        get_task("no-such-task")
    assert isinstance(TASKS["robot2d"], Task)
