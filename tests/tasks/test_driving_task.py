"""The driving benchmark as a task: registered by name, and its pieces are what the pipeline
calls (a task of one's own replaces them)."""

import dataclasses

import pytest
import torch

from abnet.envs.driving import DrivingConfig, DrivingEnv, driving_metrics
from abnet.eval import closed_loop_driving
from abnet.models import build_driving_model
from abnet.tasks import DRIVING, DrivingTask, get_task, robot_task
from abnet.train import load_dataset, train, train_driving


def test_driving_is_a_registered_task_that_robot_functions_name():
    assert get_task("driving") is DRIVING
    assert robot_task("robot2d").name == "robot2d"
    with pytest.raises(ValueError, match=r"robot task \(robot2d, manipulator.*got 'driving'"
                                         r".*train_driving"):
        train("driving", "abnet")
    with pytest.raises(ValueError, match="robot task"):
        load_dataset("unused.npz", "driving")


def test_closed_loop_uses_the_tasks_simulator_and_outcomes():
    calls = {"env": 0, "outcomes": 0}

    class CountedEnv(DrivingEnv):
        def __init__(self, config=None):
            calls["env"] += 1
            super().__init__(config)

    def outcomes(states, barriers, obstacle, *, margin):
        calls["outcomes"] += 1
        return driving_metrics(states, barriers, obstacle, margin=margin)

    torch.manual_seed(0)
    model = build_driving_model("v-e2e")
    own = dataclasses.replace(DRIVING, make_env=CountedEnv, outcomes=outcomes,
                              models={**DRIVING.models, "v-e2e": ("Mine", 1, True, False)})
    res = closed_loop_driving(model, runs=2, steps=2, seed=1, task=own)
    base = closed_loop_driving(model, runs=2, steps=2, seed=1)
    assert calls == {"env": 1, "outcomes": 1}
    assert res.metrics["label"] == "Mine" and base.metrics["label"] == "V-E2E"
    assert torch.equal(res.states, base.states)
    with pytest.raises(TypeError, match="task must be an abnet.tasks.DrivingTask"):
        closed_loop_driving(model, runs=1, steps=1, task="driving")
    # a scenario distribution of one's own reaches the task's simulator
    short = closed_loop_driving(model, runs=1, steps=1, env_config=DrivingConfig(steps=1),
                                task=own)
    assert short.states.shape[0] == 2 and calls["env"] == 2


def test_training_uses_the_tasks_data_and_model_builders(tmp_path, driving_episodes):
    import shutil
    import types

    from abnet.data import DrivingDataset
    calls = []

    def generate(root, **kwargs):  # "generates" by copying two NMPC episodes
        calls.append(("generate", kwargs["episodes"]))
        shutil.copytree(driving_episodes, root, dirs_exist_ok=True)
        return types.SimpleNamespace(generated=[0, 1])

    def dataset(root, **kwargs):
        calls.append(("dataset", root.name))
        return DrivingDataset(root, **kwargs)

    def build(kind, members=None, **options):
        calls.append(("model", kind))
        return build_driving_model(kind, members, **options)

    own = DrivingTask(generate=generate, dataset=dataset, build_model=build)
    res = train_driving("v-e2e", out=tmp_path / "run" / "v-e2e", episodes=2, epochs=1,
                        batch_size=2, seq_len=4, val_fraction=0.0, progress=False, task=own)
    assert calls == [("generate", 2), ("dataset", "data"), ("model", "v-e2e")]
    assert res.data == tmp_path / "run" / "data" and len(res.history) == 1
    with pytest.raises(ValueError, match="model must be one of"):
        train_driving("abnet-sc", out=tmp_path / "x", task=own)
    with pytest.raises(TypeError, match="task must be an abnet.tasks.DrivingTask"):
        train_driving("v-e2e", out=tmp_path / "y", task=get_task("robot2d"))
    assert DrivingTask() == DRIVING
