import pytest
import torch

from abnet.data import TrajectoryDataset
from abnet.envs import Robot2D
from abnet.experts import CBFQPExpert, generate_dataset
from abnet.train import load_policy, train
from abnet.train._dagger import concat_datasets, learner_rollout


@pytest.fixture(scope="module")
def robot_data():
    return generate_dataset(Robot2D(), n_trajectories=4, steps=50, seed=0)


def test_learner_rollout_labels_the_visited_states_with_the_expert(robot_data):
    env = Robot2D()
    trained = train("robot2d", "e2e", data=robot_data, epochs=1, seed=0, progress=False)
    expert = CBFQPExpert(env)
    new, summary = learner_rollout(trained.policy, env, expert, trained.stats,
                                   n_trajectories=3, steps=50, seed=5, first_id=10)
    assert len(new) == 150 and new.trajectories.tolist() == [10, 11, 12]
    goals = new.inputs[:, 4:5]
    torch.testing.assert_close(new.labels, expert(new.states, goals), rtol=0, atol=1e-12)
    torch.testing.assert_close(new.inputs, env.observation(new.states, goals))
    # the states are the learner's: replaying its controls from the first state gives them
    first = new.trajectory(10)
    z = trained.stats.normalize(first.inputs).float()
    with torch.no_grad():
        u = trained.policy(first.states.float(), z).double()
    nxt, _ = env.step(first.states[:-1], u[:-1])
    torch.testing.assert_close(nxt, first.states[1:], rtol=1e-5, atol=1e-4)
    with torch.no_grad():
        u_all = trained.policy(new.states.float(), trained.stats.normalize(new.inputs).float())
    assert summary["expert_gap"] == pytest.approx(
        float((u_all.double() - new.labels).square().mean()), rel=1e-5)
    both = concat_datasets(robot_data, new)
    assert len(both) == len(robot_data) + 150 and both.num_trajectories == 7


def test_train_with_dagger_aggregates_and_records_the_rounds(tmp_path, robot_data):
    out = tmp_path / "dg"
    trained = train("robot2d", "bnet", data=robot_data, epochs=1, seed=0, out=out,
                    dagger=2, progress=False)
    rounds = trained.metadata["dagger"]
    assert [r["round"] for r in rounds] == [1, 2]
    # each round adds one learner run per training trajectory: 2x, then 3x the expert data
    assert rounds[0]["samples"] * 3 == rounds[1]["samples"] * 2
    assert trained.metadata["train_samples"] == rounds[1]["samples"]
    assert all(r["min_barrier"] >= 0 for r in rounds)  # the BarrierNet learner stayed safe
    loaded = load_policy(out)
    assert loaded.metadata["dagger"] == rounds
    with pytest.raises(ValueError, match="resume is not supported with dagger"):
        train("robot2d", "bnet", data=robot_data, epochs=1, out=out, dagger=1, resume=True)
    with pytest.raises(ValueError, match="dagger must be an int >= 0"):
        train("robot2d", "bnet", data=robot_data, epochs=1, dagger=-1)


def test_concat_refuses_other_tasks(robot_data):
    other = TrajectoryDataset(
        inputs=torch.zeros(2, 6, dtype=torch.float64), labels=torch.zeros(2, 2),
        states=torch.zeros(2, 4), trajectory_ids=torch.zeros(2, dtype=torch.int64),
        time_index=torch.arange(2), metadata={"env": "manipulator", "goal_columns": [4, 5]},
    )
    with pytest.raises(ValueError, match="cannot aggregate 'robot2d' data with 5 inputs"):
        concat_datasets(robot_data, other)
