"""Bad values in data files: refused at the reader, one ValueError naming file, column, row."""

import numpy as np
import pytest
import torch
from scipy.io import savemat

from abnet.data import TrajectoryDataset, load_mat
from abnet.envs import Robot2D
from abnet.experts import generate_dataset

COLUMNS = ("px", "py", "theta", "v", "dst", "u1", "u2")


@pytest.fixture(scope="module")
def arrays(tmp_path_factory):
    """The arrays of a good robot2d .npz (3 trajectories of 10 steps)."""
    path = tmp_path_factory.mktemp("good") / "good.npz"
    generate_dataset(Robot2D(), n_trajectories=3, steps=10, seed=0).save(path)
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _matrix(rows=25):
    """A good robot2d .mat matrix: one trajectory moving forward in px."""
    m = np.zeros((rows, 7))
    m[:, 0] = np.linspace(-5.0, 5.0, rows)
    m[:, 3] = 1.0
    return m


def _with(arrays, name, fn):
    out = dict(arrays)
    out[name] = fn(out[name].copy())
    return out


def _set(value, row, col):
    def fn(a):
        a = a.astype(np.result_type(a, np.asarray(value)))
        a[row, col] = value
        return a
    return fn


NPZ_CASES = {  # name: (array, change, fragments of the message)
    "NaN in an input": ("inputs", _set(np.nan, 7, 2),
                        ["inputs column 2 ('theta')", "non-finite", "nan", "row 7"]),
    "inf in a label": ("labels", _set(-np.inf, 3, 1),
                       ["labels column 1 ('u2')", "non-finite", "row 3"]),
    "1e300 in a state": ("states", _set(1e300, 12, 0), ["states column 0", "|x| > 1e+06",
                                                        "row 12"]),
    "complex input": ("inputs", _set(1.0 + 2.0j, 4, 3),
                      ["inputs holds complex values", "column 3 ('v')", "row 4"]),
    "text labels": ("labels", lambda a: a.astype(str), ["labels must hold real numbers"]),
    "a column missing": ("labels", lambda a: a[:, :1], ["labels must have 2 columns",
                                                        "u1, u2"]),
    "one row": (None, None, ["holds 1 row(s)", "at least 2"]),
    "float trajectory ids": ("trajectory_ids", lambda a: a + 0.5,
                             ["trajectory_ids must be integers"]),
    "rows differ": ("states", lambda a: a[:-1], ["states has", "rows, inputs"]),
    # the steps order a trajectory's rows (the test trajectory's reference): they were
    # accepted, and the order of repeated ones left to argsort
    "negative steps": ("time_index", lambda a: a - 5, ["time_index is -5 at row 0",
                                                       "must be >= 0"]),
    "a step repeated": ("time_index", lambda a: np.where(np.arange(a.size) == 3, a[2], a),
                        ["time_index 2 appears twice in trajectory 0", "row 3"]),
}


@pytest.mark.parametrize("case", list(NPZ_CASES))
def test_bad_npz_values(tmp_path, arrays, case):
    name, change, fragments = NPZ_CASES[case]
    if name is None:
        bad = {k: (v[:1] if v.ndim and k not in ("format", "metadata", "stats_mean",
                                                  "stats_std") else v)
               for k, v in arrays.items()}
    else:
        bad = _with(arrays, name, change)
    path = tmp_path / "bad.npz"
    np.savez(path, **bad)
    with pytest.raises(ValueError) as err:
        TrajectoryDataset.load(path)
    message = str(err.value)
    assert str(path) in message and "\n" not in message
    for fragment in fragments:
        assert fragment in message, (fragment, message)


def test_good_npz_still_loads(tmp_path, arrays):
    np.savez(tmp_path / "ok.npz", **arrays)
    data = TrajectoryDataset.load(tmp_path / "ok.npz")
    assert data.inputs.dtype.is_floating_point and len(data) == arrays["inputs"].shape[0]
    np.testing.assert_array_equal(data.inputs.numpy(), arrays["inputs"])


MAT_CASES = {  # name: (matrix, fragments)
    "1e300 in dst": (_set(1e300, 9, 4)(_matrix()), ["column 4 ('dst')", "|x| > 1e+06",
                                                     "row 9"]),
    "NaN in u1": (_set(np.nan, 0, 5)(_matrix()), ["column 5 ('u1')", "non-finite", "row 0"]),
    "complex px": (_set(3.0 + 1e-3j, 2, 0)(_matrix()), ["complex values", "column 0 ('px')",
                                                         "row 2", "must be real"]),
    "one row": (_matrix(1), ["holds 1 row(s)"]),
    "only one-row trajectories": (_matrix(4)[::-1].copy(), ["every one of its 4 trajectories",
                                                            "single row"]),
    "six columns": (_matrix()[:, :6], ["must be a matrix with 7 columns", "shape (25, 6)"]),
}


@pytest.mark.parametrize("case", list(MAT_CASES))
def test_bad_mat_values(tmp_path, case):
    matrix, fragments = MAT_CASES[case]
    path = tmp_path / "bad.mat"
    savemat(path, {"data": matrix})
    with pytest.raises(ValueError) as err:
        load_mat(path, "robot2d")
    message = str(err.value)
    assert str(path) in message and "\n" not in message
    for fragment in fragments:
        assert fragment in message, (fragment, message)


def test_good_mat_still_loads(tmp_path):
    savemat(tmp_path / "ok.mat", {"data": _matrix()})
    data = load_mat(tmp_path / "ok.mat", "robot2d")
    np.testing.assert_array_equal(data.inputs.numpy(), _matrix()[:, :5])
    # the bound is on magnitudes, not a clip: a value just inside it is kept exactly
    m = _set(-1e6, 3, 4)(_matrix())
    savemat(tmp_path / "edge.mat", {"data": m})
    assert float(load_mat(tmp_path / "edge.mat", "robot2d").inputs[3, 4]) == -1e6


@pytest.mark.parametrize("key, change, fragments", [
    ("states", lambda v: v.index_put_((torch.tensor([3]), torch.tensor([1])),
                                      torch.tensor(float("nan"), dtype=v.dtype)),
     ["states column 1 ('d')", "non-finite", "row 3"]),
    ("controls", lambda v: v.index_put_((torch.tensor([5]), torch.tensor([0])),
                                        torch.tensor(1e10, dtype=v.dtype)),
     ["controls column 0 ('a')", "|x| > 1e+06", "row 5"]),
    ("controls", lambda v: v.to(torch.complex128), ["controls holds complex values"]),
    ("controls", lambda v: v[:-1], ["T >= 1 controls and T + 1 states", "13 states"]),
])
def test_bad_driving_episode_values(tmp_path, driving_episodes, key, change, fragments):
    import shutil

    from abnet.data._driving import DrivingDataset, episode_path

    root = tmp_path / "data"
    shutil.copytree(driving_episodes, root)
    path = episode_path(root, 1)
    record = torch.load(path, weights_only=True)
    record[key] = change(record[key].clone())
    torch.save(record, path)
    with pytest.raises(ValueError) as err:
        DrivingDataset(root)
    message = str(err.value)
    assert str(path) in message and "\n" not in message
    for fragment in fragments:
        assert fragment in message, (fragment, message)
