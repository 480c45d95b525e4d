import os
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.io import savemat

from abnet.data import (
    NormStats,
    TrajectoryDataset,
    load_mat,
    merge_every,
    select_test_trajectory,
    split_every,
    split_trajectories,
)

F64 = torch.float64
SHARED = Path(__file__).parents[2].parent / "shared" / "data" / "robot2d"


def _toy(n_traj=4, steps=5, env="robot2d"):
    ids = torch.arange(n_traj).repeat_interleave(steps)
    t = torch.arange(steps).repeat(n_traj)
    goal = (ids.to(F64) - 1.5).unsqueeze(-1)  # -1.5, -0.5, 0.5, 1.5
    states = torch.stack([t.to(F64), ids.to(F64), 0 * goal[:, 0], 1 + t.to(F64)], -1)
    return TrajectoryDataset(
        inputs=torch.cat([states, goal], -1),
        labels=torch.stack([goal[:, 0], t.to(F64)], -1),
        states=states,
        trajectory_ids=ids,
        time_index=t,
        metadata={"env": env, "goal_columns": [4], "note": [1, 2]},
    )


def test_norm_stats():
    z = torch.tensor([[1.0, 5.0], [3.0, 5.0]], dtype=F64)
    s = NormStats.from_inputs(z)
    torch.testing.assert_close(s.mean, torch.tensor([2.0, 5.0], dtype=F64))
    torch.testing.assert_close(s.std, torch.tensor([1.0, 1.0], dtype=F64))  # zero spread -> 1
    torch.testing.assert_close(s.normalize(z), torch.tensor([[-1.0, 0.0], [1.0, 0.0]], dtype=F64))
    torch.testing.assert_close(s.denormalize(s.normalize(z)), z)
    with pytest.raises(ValueError, match=r"inputs must be a tensor of shape \(N, d\)"):
        NormStats.from_inputs(torch.zeros(3))


def test_save_load_round_trip(tmp_path):
    data = _toy().with_stats()
    path = data.save(tmp_path / "sub" / "toy")
    assert path.name == "toy.npz" and path.is_file()
    assert os.listdir(path.parent) == ["toy.npz"]  # no temp file left behind
    back = TrajectoryDataset.load(path)
    for name in ("inputs", "labels", "states", "trajectory_ids", "time_index"):
        torch.testing.assert_close(getattr(back, name), getattr(data, name))
    assert back.metadata == data.metadata
    torch.testing.assert_close(back.stats.mean, data.stats.mean)
    torch.testing.assert_close(back.normalized_inputs(), data.normalized_inputs())
    # overwriting replaces the file atomically
    _toy(n_traj=2).save(path)
    assert len(TrajectoryDataset.load(path)) == 10


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no dataset file"):
        TrajectoryDataset.load(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(ValueError, match="is not a TrajectoryDataset file"):
        TrajectoryDataset.load(tmp_path / "other.npz")
    bad = _toy()
    with pytest.raises(ValueError, match="metadata must be JSON-serialisable"):
        TrajectoryDataset(
            bad.inputs,
            bad.labels,
            bad.states,
            bad.trajectory_ids,
            bad.time_index,
            {"env": "robot2d", "x": object()},
        ).save(tmp_path / "x")


def test_container_validation():
    d = _toy()
    with pytest.raises(ValueError, match="labels must have 20 rows"):
        TrajectoryDataset(
            d.inputs, d.labels[:3], d.states, d.trajectory_ids, d.time_index, d.metadata
        )
    with pytest.raises(
        ValueError, match=r"trajectory_ids must be an int64 tensor of shape \(20,\)"
    ):
        TrajectoryDataset(
            d.inputs, d.labels, d.states, d.trajectory_ids.int(), d.time_index, d.metadata
        )
    with pytest.raises(ValueError, match="metadata must be a dict with an 'env' entry"):
        TrajectoryDataset(d.inputs, d.labels, d.states, d.trajectory_ids, d.time_index, {})
    with pytest.raises(ValueError, match="trajectory_id 9 not in the dataset"):
        d.trajectory(9)
    with pytest.raises(ValueError, match="stats is None"):
        d.normalized_inputs()


def test_splits():
    d = _toy()
    train, valid = split_every(d, k=10)
    assert len(valid) == 2 and len(train) == 18
    torch.testing.assert_close(valid.inputs, d.inputs[[0, 10]])
    torch.testing.assert_close(train.stats.mean, d.inputs[torch.arange(20) % 10 != 0].mean(0))
    assert valid.stats is train.stats
    tr, va = split_trajectories(d, 0.25, seed=0)
    assert va.num_trajectories == 1 and tr.num_trajectories == 3
    assert not set(va.trajectories.tolist()) & set(tr.trajectories.tolist())
    tr2, _ = split_trajectories(d, 0.25, seed=0)
    torch.testing.assert_close(tr2.inputs, tr.inputs)
    with pytest.raises(ValueError, match="k must be an int >= 2, received 1"):
        split_every(d, k=1)
    with pytest.raises(ValueError, match=r"valid_fraction must be a float in \(0, 1\)"):
        split_trajectories(d, 1.0)
    with pytest.raises(ValueError, match="at least 2 trajectories"):
        split_trajectories(d.trajectory(0), 0.5)


def test_merge_every_inverts_split_every():
    d = _toy(n_traj=3, steps=7)  # 21 rows: valid gets rows 0, 10, 20
    train, valid = split_every(d, k=10)
    merged = merge_every(train, valid, k=10)
    for name in ("inputs", "labels", "states", "trajectory_ids", "time_index"):
        assert torch.equal(getattr(merged, name), getattr(d, name)), name
    with pytest.raises(ValueError, match="valid must hold every 10-th of the 20 merged rows"):
        merge_every(train.select(torch.arange(1, len(train))), valid, k=10)
    shuffled = valid.select(torch.tensor([2, 1, 0]))  # ids 2, 1, 0: not the same trajectories
    with pytest.raises(ValueError, match="disagree on the trajectories"):
        merge_every(train, shuffled, k=10)


def test_select_test_trajectory():
    d = _toy()
    tt = select_test_trajectory(d, goal=0.4)
    assert tt.trajectory_id == 2 and tt.goal.tolist() == [0.5]
    assert tt.labels.shape == (5, 2) and tt.states.shape == (5, 4)
    torch.testing.assert_close(tt.x0, d.trajectory(2).states[0])
    assert select_test_trajectory(d).trajectory_id == 1  # mean goal 0: tie -0.5 / 0.5 -> lowest id
    with pytest.raises(ValueError, match=r"goal must have 1 entries \(goal columns \[4\]\)"):
        select_test_trajectory(d, goal=[1.0, 2.0])


def test_load_mat_errors(tmp_path):
    savemat(tmp_path / "six.mat", {"data": np.zeros((4, 6))})
    with pytest.raises(ValueError, match=r"must be a matrix with 7 columns for env='robot2d'"):
        load_mat(tmp_path / "six.mat")
    with pytest.raises(ValueError, match="with 8 columns for env='manipulator'"):
        load_mat(tmp_path / "six.mat", env="manipulator")
    savemat(tmp_path / "nodata.mat", {"foo": np.zeros((4, 7))})
    with pytest.raises(ValueError, match=r"has no variable 'data'; variables found: \['foo'\]"):
        load_mat(tmp_path / "nodata.mat")
    with pytest.raises(ValueError, match=r"env must be one of \['manipulator', 'robot2d'\]"):
        load_mat(tmp_path / "nodata.mat", env="driving")
    with pytest.raises(FileNotFoundError, match="no .mat file"):
        load_mat(tmp_path / "absent.mat")
    (tmp_path / "junk.mat").write_bytes(b"not a mat file at all" * 10)
    with pytest.raises(ValueError, match="not a readable .mat file"):
        load_mat(tmp_path / "junk.mat")


def test_load_mat_robot_and_manipulator_segmentation(tmp_path):
    robot = np.zeros((7, 7))
    robot[:, 0] = [5, 6, 7, 5, 6, 5, 9]  # px drops at rows 3 and 5
    savemat(tmp_path / "r.mat", {"data": robot})
    d = load_mat(tmp_path / "r.mat")
    assert d.trajectory_ids.tolist() == [0, 0, 0, 1, 1, 2, 2]
    assert d.time_index.tolist() == [0, 1, 2, 0, 1, 0, 1]
    man = np.zeros((6, 8))
    man[:, 0] = [0.0, 0.1, 0.2, 2.0, 2.1, 2.2]  # jump of 1.8 rad at row 3 (same goal)
    man[:, 4:6] = [[1, 1], [1, 1], [1, 1], [1, 1], [1, 1], [2, 1]]  # goal change at row 5
    savemat(tmp_path / "m.mat", {"data": man})
    d = load_mat(tmp_path / "m.mat", env="manipulator")
    assert d.trajectory_ids.tolist() == [0, 0, 0, 1, 1, 2]
    assert d.inputs.shape == (6, 6) and d.labels.shape == (6, 2) and d.goals.shape == (6, 2)


@pytest.mark.skipif(not SHARED.is_dir(), reason="authors' robot2d data not available")
def test_load_shared_robot_data():
    train = load_mat(SHARED / "dataM_train.mat")
    valid = load_mat(SHARED / "dataM_valid.mat")
    assert len(train) == 12111 and len(valid) == 1346
    assert train.num_trajectories == 101 and valid.num_trajectories == 101
    assert train.inputs.dtype == F64 and train.labels.shape == (12111, 2)
    dst = torch.stack([train.trajectory(i).goals[0, 0] for i in range(101)])
    torch.testing.assert_close(dst, torch.linspace(-10.01, 9.99, 101, dtype=F64), atol=1e-9, rtol=0)
    # every trajectory has a single destination and moves forward in x
    for i in (0, 50, 100):
        t = train.trajectory(i)
        assert bool((t.goals == t.goals[0]).all()) and bool(
            (t.states[1:, 0] > t.states[:-1, 0]).all()
        )
    # the validation file starts at the standard initial state (5, 15, 0, 2)
    torch.testing.assert_close(valid.states[0], torch.tensor([5.0, 15.0, 0.0, 2.0], dtype=F64))
    # v advances with u2 held over the step: v_{k+1} = v_k + 0.1 u2_k (authors' dt = 0.1)
    t = train.trajectory(30)
    step = t.states[1:, 0] - t.states[:-1, 0]
    gaps = step < 0.15 * t.states[:-1, 3]  # consecutive rows (every 10th step is in valid)
    dv = (t.states[1:, 3] - t.states[:-1, 3])[gaps]
    torch.testing.assert_close(dv, 0.1 * t.labels[:-1, 1][gaps], atol=1e-9, rtol=0)
    tt = select_test_trajectory(train, goal=0.0)
    assert tt.goal.item() == pytest.approx(-0.01)


@pytest.mark.skipif(not (SHARED / "dataM_valid.mat").is_file(), reason="needs ../shared data")
def test_merge_shared_robot_files_restores_full_rate_trajectories():
    full = merge_every(load_mat(SHARED / "dataM_train.mat"), load_mat(SHARED / "dataM_valid.mat"))
    assert len(full) == 13457 and full.num_trajectories == 101
    for i in (0, 50, 100):
        t = full.trajectory(i)
        assert bool((t.time_index == torch.arange(len(t))).all())
        # (the authors' trajectories after the first start one step after (5, 15, 0, 2))
        assert 5.0 <= float(t.states[0, 0]) <= 5.21
        # every consecutive pair is one dt = 0.1 step: v_{k+1} = v_k + 0.1 u2_k throughout
        dv = t.states[1:, 3] - t.states[:-1, 3]
        torch.testing.assert_close(dv, 0.1 * t.labels[:-1, 1], atol=1e-9, rtol=0)
