"""Edited checkpoints: every loader refuses them with one error naming the file and the field.

Each case edits one field of a valid checkpoint the way a hand edit, a script of other code or
a half-written conversion would, and expects the field's name in a ``ValueError`` (the CLI:
one ``error:`` line, exit 2, no traceback) before any model is built or evaluated.
"""

import math
import shutil

import pytest
import torch

from abnet.checkpoint import (
    CHECKPOINT_NAME,
    FORMAT,
    check_norm_stats,
    load_checkpoint,
    load_driving_model,
    save_checkpoint,
    save_driving_model,
)
from abnet.cli import main
from abnet.models import MODELS, build_driving_model, build_policy
from abnet.tasks import robot_task
from abnet.train import load_policy, train


def _first_float(state):
    return next(k for k, v in state["model_state"].items() if v.is_floating_point())


def _set(*keys, value):
    def edit(state):
        *parents, last = keys
        node = state
        for key in parents:
            node = node[key]
        node[last] = value(node[last]) if callable(value) else value
    return edit


def _drop(*keys):
    def edit(state):
        *parents, last = keys
        node = state
        for key in parents:
            node = node[key]
        del node[last]
    return edit


def _weights(change):
    def edit(state):
        key = _first_float(state)
        state["model_state"][key] = change(state["model_state"][key])
    return edit


def _drop_weight(state):
    del state["model_state"][_first_float(state)]


def _extra_weight(state):
    state["model_state"]["head.extra"] = torch.zeros(3)


def _nan_entry(t):
    t = t.clone()
    t.view(-1)[0] = math.nan
    return t


# (id, edit, the text the error must hold after "checkpoint FILE: ")
ROBOT_CASES = [
    # weights
    ("weights-cast-to-int", _weights(lambda t: t.to(torch.int64)), "model_state["),
    ("weights-cast-to-bool", _weights(lambda t: t > 0), "model_state["),
    ("weight-nan", _weights(_nan_entry), "non-finite values"),
    ("weight-inf", _weights(lambda t: torch.full_like(t, math.inf)), "non-finite values"),
    ("weight-wrong-shape", _weights(lambda t: t.reshape(-1)[:-1].clone()), "has shape"),
    ("weight-transposed", _weights(lambda t: t.reshape(-1, 1).clone()), "has shape"),
    ("weight-missing", _drop_weight, "is missing"),
    ("weight-unexpected", _extra_weight, "is not a key of the model"),
    ("weight-a-list", _weights(lambda t: t.tolist()), "(must be a tensor)"),
    ("model_state-missing", _drop("model_state"), "model_state is missing"),
    ("model_state-a-list", _set("model_state", value=list), "model_state is a list"),
    # normalisation statistics
    ("std-negative", _set("metadata", "stats_std", value=lambda v: [-abs(x) for x in v]),
     "metadata.stats_std has"),
    ("std-one-zero", _set("metadata", "stats_std", value=lambda v: [0.0, *v[1:]]),
     "metadata.stats_std has 1 values <= 0"),
    ("std-nan", _set("metadata", "stats_std", value=lambda v: [math.nan, *v[1:]]),
     "metadata.stats_std has 1 non-finite"),
    ("std-missing", _drop("metadata", "stats_std"), "metadata.stats_std is missing"),
    ("std-a-string", _set("metadata", "stats_std", value="1,1,1"), "metadata.stats_std is a"),
    ("mean-wrong-length", _set("metadata", "stats_mean", value=lambda v: v[:-1]),
     "metadata.stats_mean has"),
    ("mean-too-long", _set("metadata", "stats_mean", value=lambda v: [*v, 0.0]),
     "metadata.stats_mean has"),
    ("mean-inf", _set("metadata", "stats_mean", value=lambda v: [math.inf, *v[1:]]),
     "metadata.stats_mean has 1 non-finite"),
    ("mean-strings", _set("metadata", "stats_mean", value=lambda v: [str(x) for x in v]),
     "metadata.stats_mean is a list"),
    # beyond what data abnet reads can give: the noise level was blamed (eval) instead
    ("mean-1e308", _set("metadata", "stats_mean", value=lambda v: [1e308, *v[1:]]),
     "metadata.stats_mean has 1 values that are not at most 1e+06 in magnitude"),
    ("std-subnormal", _set("metadata", "stats_std", value=lambda v: [1e-320, *v[1:]]),
     "metadata.stats_std has 1 values that are not in [1e-30, 1e+06]"),
    # counters and history
    ("epoch-negative", _set("epoch", value=-5), "epoch is -5 (must be >= 0)"),
    ("epoch-missing", _drop("epoch"), "epoch is missing"),
    ("epoch-a-string", _set("epoch", value="1"), "epoch is a str"),
    ("epoch-a-float", _set("epoch", value=1.5), "epoch is a float"),
    ("epoch-a-bool", _set("epoch", value=True), "epoch is a bool"),
    ("epoch-beyond-epochs", _set("epoch", value=7), "epoch is 7, beyond the run's"),
    ("history-a-string", _set("history", value="[]"), "history is a str"),
    ("history-of-numbers", _set("history", value=[1.0]), "history[0] is a float"),
    ("history-field-a-string", _set("history", value=[{"epoch": 1, "train_loss": "low"}]),
     "history[0].train_loss is a str"),
    ("finalized-a-string", _set("finalized", value="no"), "finalized is a str"),
    # metadata and model config
    ("metadata-a-list", _set("metadata", value=lambda m: list(m)), "metadata is a list"),
    ("task-a-number", _set("metadata", "task", value=2), "metadata.task is a int"),
    ("task-unknown", _set("metadata", "task", value="nosuch"), "metadata.task is not a robot"),
    ("model-missing", _drop("model"), "model is missing"),
    ("model-a-string", _set("model", value="e2e"), "model is a str"),
    ("model-name-missing", _drop("model", "name"), "model.name is missing"),
    ("model-name-unknown", _set("model", "name", value="nosuch"), "model does not build"),
    ("in_features-a-string", _set("model", "in_features", value="5"), "model.in_features"),
    ("in_features-zero", _set("model", "in_features", value=0), "model.in_features is 0"),
    ("hidden-a-string", _set("model", "hidden", value="8,8"), "model.hidden"),
    ("hidden-wider", _set("model", "hidden", value=lambda h: [2 * x for x in h]), "has shape"),
    ("options-a-list", _set("model", "options", value=[]), "model.options"),
]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ckpt") / "run"
    assert main(["train", "robot2d", "--model", "e2e", "--epochs", "1", "--trajectories", "2",
                 "--out", str(out), "--no-progress"]) == 0
    return out


def _edited(run, tmp_path, edit):
    folder = tmp_path / "edited"
    shutil.copytree(run, folder)
    state = load_checkpoint(folder)
    edit(state)
    save_checkpoint(state, folder / CHECKPOINT_NAME)
    return folder


def _one_error_line(capsys, code, file, text):
    captured = capsys.readouterr()
    assert code == 2, captured.err
    assert captured.err.count("\n") == 1 and "Traceback" not in captured.err, captured.err
    assert captured.err.startswith(f"error: checkpoint {file}: "), captured.err
    assert text in captured.err, captured.err


def test_the_valid_checkpoint_loads_and_evaluates(run, capsys):
    trained = load_policy(run)
    assert trained.metadata["epoch"] == 1 and trained.stats.std.gt(0).all()
    capsys.readouterr()
    assert main(["eval", "robot2d", "--checkpoint", str(run), "--test-data",
                 str(run / "data.npz"), "--runs", "1", "--steps", "2"]) == 0


@pytest.mark.parametrize(("edit", "text"), [c[1:] for c in ROBOT_CASES],
                         ids=[c[0] for c in ROBOT_CASES])
def test_load_policy_refuses(run, tmp_path, edit, text):
    folder = _edited(run, tmp_path, edit)
    with pytest.raises(ValueError) as info:
        load_policy(folder)
    message = str(info.value)
    assert message.startswith(f"checkpoint {folder / CHECKPOINT_NAME}: ") and text in message


@pytest.mark.parametrize(("edit", "text"), [c[1:] for c in ROBOT_CASES],
                         ids=[c[0] for c in ROBOT_CASES])
def test_cli_eval_refuses(run, tmp_path, capsys, edit, text):
    folder = _edited(run, tmp_path, edit)
    capsys.readouterr()
    code = main(["eval", "robot2d", "--checkpoint", str(folder), "--test-data",
                 str(run / "data.npz"), "--runs", "1", "--steps", "2"])
    _one_error_line(capsys, code, folder / CHECKPOINT_NAME, text)


@pytest.fixture(scope="module")
def unfinished(run, tmp_path_factory):
    """The run as it stood before its model was finalized: a run that can be continued."""
    folder = tmp_path_factory.mktemp("unfinished") / "run"
    shutil.copytree(run, folder)
    state = load_checkpoint(folder)
    assert state["finalized"] is True and state["epoch"] == 1
    state["finalized"] = False
    save_checkpoint(state, folder / CHECKPOINT_NAME)
    return folder


def _optimizer_params(change):
    def edit(state):
        group = state["optimizer"]["param_groups"][0]
        group["params"] = change(group["params"])
    return edit


def _optimizer_moment(state):
    entry = next(iter(state["optimizer"]["state"].values()))
    entry["exp_avg"] = entry["exp_avg"].reshape(-1)[:1].clone()


RESUME_CASES = [
    ("epoch-negative", _set("epoch", value=-5), "epoch is -5 (must be >= 0)"),
    ("epoch-a-string", _set("epoch", value="1"), "epoch is a str"),
    ("history-a-string", _set("history", value="epoch 1"), "history is a str"),
    ("history-missing", _drop("history"), "history is missing"),
    ("history-field-a-list", _set("history", value=[{"train_loss": [1.0]}]),
     "history[0].train_loss is a list"),
    ("optimizer-missing", _drop("optimizer"), "optimizer is missing"),
    ("optimizer-a-list", _set("optimizer", value=[]), "optimizer is a list"),
    ("optimizer-state-a-list", _set("optimizer", "state", value=[]), "optimizer.state is a"),
    ("optimizer-groups-missing", _drop("optimizer", "param_groups"), "optimizer.param_groups"),
    ("optimizer-params-a-string", _optimizer_params(lambda p: "all"),
     "optimizer.param_groups"),
    ("optimizer-params-too-few", _optimizer_params(lambda p: p[:1]),
     "optimizer cannot be restored"),
    ("optimizer-moment-wrong-shape", _optimizer_moment, "optimizer.state"),
    ("rng-missing", _drop("rng"), "rng is missing"),
    ("rng-a-string", _set("rng", value="seed 0"), "rng is a str"),
    ("rng-python-a-string", _set("rng", "python", value="x"), "rng.python is a str"),
    ("rng-torch-a-float-tensor", _set("rng", "torch", value=lambda t: t.double()),
     "rng.torch is a torch.float64 tensor"),
    ("rng-torch-truncated", _set("rng", "torch", value=lambda t: t[:10].clone()),
     "rng cannot be restored"),
    ("rng-numpy-key-a-list", _set("rng", "numpy", "key", value=lambda t: t.tolist()),
     "rng.numpy.key is a list"),
    ("plan-a-string", _set("plan", value="e2e"), "plan is a str"),
    ("train_config-a-list", _set("train_config", value=[]), "train_config is a list"),
    ("weights-cast-to-int", _weights(lambda t: t.to(torch.int32)), "model_state["),
    ("weight-wrong-shape", _weights(lambda t: torch.cat([t.reshape(-1)] * 2)), "has shape"),
    ("model_state-missing", _drop("model_state"), "model_state is missing"),
]


@pytest.mark.parametrize(("edit", "text"), [c[1:] for c in RESUME_CASES],
                         ids=[c[0] for c in RESUME_CASES])
def test_cli_train_resume_refuses(unfinished, tmp_path, capsys, edit, text):
    folder = _edited(unfinished, tmp_path, edit)
    before = (folder / CHECKPOINT_NAME).read_bytes()
    capsys.readouterr()
    code = main(["train", "robot2d", "--model", "e2e", "--epochs", "2",
                 "--out", str(folder), "--resume", "--no-progress"])
    _one_error_line(capsys, code, folder / CHECKPOINT_NAME, text)
    assert (folder / CHECKPOINT_NAME).read_bytes() == before  # the run was left as it was


@pytest.mark.parametrize(("edit", "text"), [
    (_set("epoch", value=-5), "epoch is -5"),
    (_set("history", value="epoch 1"), "history is a str"),
    (_set("rng", "python", value=3), "rng.python is a int"),
    (_weights(lambda t: t.to(torch.int64)), "model_state["),
], ids=["epoch-negative", "history-a-string", "rng-python-a-number", "weights-cast-to-int"])
def test_train_resume_refuses(unfinished, tmp_path, edit, text):
    folder = _edited(unfinished, tmp_path, edit)
    with pytest.raises(ValueError) as info:
        train("robot2d", "e2e", epochs=2, out=folder, resume=True, generate_trajectories=2,
              progress=False)
    assert str(info.value).startswith(f"checkpoint {folder / CHECKPOINT_NAME}: ")
    assert text in str(info.value)


@pytest.mark.parametrize("finalized", [False, True])
@pytest.mark.parametrize("task", ["robot2d", "manipulator"])
@pytest.mark.parametrize("name", sorted(MODELS))
def test_a_checkpoint_of_every_robot_model_loads(tmp_path, name, task, finalized):
    robot = robot_task(task)
    env = robot.make_env()
    torch.manual_seed(0)
    policy = build_policy(name, robot.hocbf(env), env.obs_dim, hidden=(8, 8),
                          finalized=finalized)
    size = env.obs_dim
    save_checkpoint({
        "format": FORMAT, "epoch": 0, "model": policy.describe(),
        "model_state": {k: v.contiguous() for k, v in policy.state_dict().items()},
        "history": [], "finalized": finalized, "finalize_info": {},
        "metadata": {"task": task, "stats_mean": [0.5] * size, "stats_std": [2.0] * size},
    }, tmp_path)
    trained = load_policy(tmp_path)
    for key, value in policy.state_dict().items():
        assert torch.equal(trained.policy.state_dict()[key], value), key
    assert trained.stats.std.tolist() == [2.0] * size


def test_the_valid_checkpoint_resumes(unfinished, tmp_path, capsys):
    folder = tmp_path / "again"
    shutil.copytree(unfinished, folder)
    assert main(["train", "robot2d", "--model", "e2e", "--epochs", "2",
                 "--out", str(folder), "--resume", "--no-progress"]) == 0
    assert load_checkpoint(folder)["epoch"] == 2


@pytest.mark.parametrize(("values", "text"), [
    ([1.0, 2.0], "has 2 values, the model's input size is 3"),
    ([1.0, -2.0, 0.0], "has 2 values <= 0"),
    ((1.0, math.nan, 1.0), "has 1 non-finite"),
    ([1, True, 1], "is a list"),
])
def test_norm_stats_check(values, text):
    with pytest.raises(ValueError, match="^checkpoint f.pt: metadata.stats_std ") as info:
        check_norm_stats({"stats_mean": [0.0, 0.0, 0.0], "stats_std": values}, 3, "f.pt")
    assert text in str(info.value)
    check_norm_stats({"stats_mean": [0.0, 0.0, 0.0], "stats_std": [1.0, 2.0, 0.5]}, 3, "f.pt")


@pytest.fixture(scope="module")
def driving(tmp_path_factory):
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("driving") / "model"
    save_driving_model(build_driving_model("v-e2e"), folder)
    return folder


def _drop_config_field(state):
    del state["model"][next(iter(state["model"]))]


DRIVING_CASES = [
    ("model-missing", _drop("model"), "model is missing"),
    ("model-a-string", _set("model", value="v-e2e"), "model is a str"),
    ("model-field-missing", _drop_config_field, "model does not build a driving model"),
    ("model-field-mistyped", _set("model", "image_shape", value=7),
     "model does not build a driving model"),
    ("model_state-missing", _drop("model_state"), "model_state is missing"),
    ("model_state-a-string", _set("model_state", value="weights"), "model_state is a str"),
    ("weight-missing", _drop_weight, "is missing"),
    ("weight-wrong-shape", _weights(lambda t: t.reshape(-1)[:1].clone()), "has shape"),
    ("weights-cast-to-int", _weights(lambda t: t.to(torch.int64)), "model_state["),
    ("weight-nan", _weights(_nan_entry), "non-finite values"),
    ("epoch-missing", _drop("epoch"), "epoch is missing"),
    ("epoch-a-string", _set("epoch", value="0"), "epoch is a str"),
    ("epoch-negative", _set("epoch", value=-1), "epoch is -1"),
    ("history-a-dict", _set("history", value={}), "history is a dict"),
    ("finalized-a-number", _set("finalized", value=1), "finalized is a int"),
]


def test_the_valid_driving_checkpoint_loads(driving):
    model, payload = load_driving_model(driving)
    assert payload["metadata"]["task"] == "driving" and not model.training


@pytest.mark.parametrize(("edit", "text"), [c[1:] for c in DRIVING_CASES],
                         ids=[c[0] for c in DRIVING_CASES])
def test_load_driving_model_refuses(driving, tmp_path, edit, text):
    folder = _edited(driving, tmp_path, edit)
    with pytest.raises(ValueError) as info:
        load_driving_model(folder)
    message = str(info.value)
    assert message.startswith(f"checkpoint {folder / CHECKPOINT_NAME}: ") and text in message


@pytest.mark.parametrize(("edit", "text"), [c[1:] for c in DRIVING_CASES[::3]],
                         ids=[c[0] for c in DRIVING_CASES[::3]])
def test_cli_eval_driving_refuses(driving, tmp_path, capsys, edit, text):
    folder = _edited(driving, tmp_path, edit)
    capsys.readouterr()
    code = main(["eval", "driving", "--checkpoint", str(folder), "--runs", "1"])
    _one_error_line(capsys, code, folder / CHECKPOINT_NAME, text)
