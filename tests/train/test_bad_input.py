"""Bad input of abnet.train: train()'s settings, TrainedPolicy.control's inputs, pretrained
cards edited by hand. Each case is one clear error naming the argument or the card field."""

import json
import shutil

import pytest
import torch

from abnet.data import NormStats
from abnet.experts import generate_dataset
from abnet.models import build_policy
from abnet.tasks import get_task
from abnet.train import TrainedPolicy, load_pretrained, train
from abnet.train._pretrained import PRETRAINED_DIR

NAN, INF = float("nan"), float("inf")


@pytest.fixture(scope="module")
def tiny():
    return generate_dataset(get_task("robot2d").make_env(), n_trajectories=3, steps=10, seed=0)


@pytest.mark.parametrize(("settings", "error", "fragment"), [
    ({"epochs": 0}, ValueError, r"epochs must be an int >= 1, got 0"),
    ({"lr": INF}, ValueError, r"lr must be a positive finite number <= 1e\+30"),
    ({"lr": 1e300}, ValueError,
     r"\(Adam's step lr / \(1 - beta1\) must stay a float32\), got 1e\+300"),
    ({"seed": -1}, ValueError, r"seed must be an int in \[0, 2\*\*63\), got -1"),
    ({"seed": 2**70}, ValueError, r"seed must be an int in \[0, 2\*\*63\), got 1180591620"),
    ({"options": [("dropout", 0.2)]}, TypeError, "options must be a dict of model options, "
     "got list"),
], ids=["epochs-0", "lr-inf", "lr-beyond-float32", "seed-negative", "seed-beyond-int64",
        "options-list"])
def test_train_settings_refused_before_any_work(tiny, settings, error, fragment):
    """epochs=0 returned an untrained policy; lr=inf ran into a non-finite-parameter stop and
    lr=1e300 into torch's 'value cannot be converted to type float without overflow';
    a seed beyond int64 failed with 'Overflow when unpacking long long'; a list of options
    with "'list' object is not a mapping"."""
    with pytest.raises(error, match=fragment):
        train("robot2d", "e2e-mcd" if "options" in settings else "e2e", data=tiny,
              progress=False, **{"epochs": 1, **settings})


def _trained(model):
    task = get_task("robot2d")
    env = task.make_env()
    torch.manual_seed(0)
    policy = build_policy(model, task.hocbf(env), env.obs_dim, hidden=(8,))
    stats = NormStats(torch.tensor([40.0, 15, 0, 3, 0], dtype=torch.float64),
                      torch.tensor([15.0, 6, 2, 2, 6], dtype=torch.float64))
    return TrainedPolicy(policy.eval(), task, stats, {})


@pytest.mark.parametrize("model", ["e2e", "bnet"])
@pytest.mark.parametrize(("row", "column", "name"), [(1, 2, "state"), (2, 0, "goal")])
def test_control_refuses_non_finite_inputs_by_name(model, row, column, name):
    """e2e returned u = NaN flagged feasible; bnet said 'F must be finite' (the QP's)."""
    state, goal = torch.zeros(3, 4), torch.zeros(3, 1)
    (state if name == "state" else goal)[row, column] = NAN
    with pytest.raises(ValueError, match=rf"{name} must be finite: sample {row} is"):
        _trained(model).control(state, goal)


def test_control_flags_a_non_finite_control_of_finite_inputs():
    """A float32 model fed a finite float64 state beyond the float32 range: its control is
    NaN, and the sample is not feasible (it was flagged feasible)."""
    trained = _trained("e2e")
    state = torch.tensor([[1e300, 1e300, 0.0, 0.0], [40.0, 15.0, 1.0, 1.0]],
                         dtype=torch.float64)
    u, info = trained.control(state, torch.zeros(2, 1, dtype=torch.float64), return_info=True)
    assert not bool(torch.isfinite(u[0]).all()) and bool(torch.isfinite(u[1]).all())
    assert info.feasible.tolist() == [False, True]


def _edited_card(tmp_path, edit, name="robot2d/bnet"):
    root = tmp_path / "cards"
    shutil.copytree(PRETRAINED_DIR, root)
    path = root / f"{name}.json"
    card = json.loads(path.read_text())
    edit(card)
    path.write_text(json.dumps(card))
    return root, path


@pytest.mark.parametrize(("edit", "fragment"), [
    (lambda c: c["weights"].pop("file"), "weights.file is missing (must be a str)"),
    (lambda c: c.pop("checkpoint"), "checkpoint is missing (must be a dict)"),
    (lambda c: c["checkpoint"].__setitem__("epoch", "9"), "checkpoint.epoch is str"),
    (lambda c: c.__setitem__("task", "manipulator"), "name / task are 'robot2d/bnet' / "
     "'manipulator', but the card's place names 'robot2d/bnet'"),
    (lambda c: c.__setitem__("name", "robot2d/other"), "name / task are 'robot2d/other'"),
    (lambda c: c["checkpoint"]["metadata"].__setitem__("task", "manipulator"),
     "checkpoint.metadata.task is 'manipulator', the card's task is 'robot2d'"),
    (lambda c: c["weights"].__setitem__("file", "../../bnet.safetensors"),
     "weights.file is '../../bnet.safetensors': must be a file name beside the card"),
], ids=["no-weights-file", "no-checkpoint", "epoch-str", "other-task", "other-name",
        "metadata-task", "weights-outside"])
def test_edited_pretrained_cards_are_refused_by_field(tmp_path, edit, fragment):
    """Missing fields were KeyError tracebacks; a card naming another task or name loaded."""
    root, path = _edited_card(tmp_path, edit)
    with pytest.raises(ValueError) as caught:
        load_pretrained("robot2d/bnet", root=root)
    assert str(caught.value).startswith(f"pretrained card {path}: ")
    assert fragment in str(caught.value)


def test_a_card_that_is_not_json_is_named(tmp_path):
    root, path = _edited_card(tmp_path, lambda c: None)
    path.write_text("{not json")
    with pytest.raises(ValueError, match=rf"pretrained card {path}: not readable JSON"):
        load_pretrained("robot2d/abnet-10", root=root)
