"""Bad inputs to the closed-loop evaluation and to the training that feeds it.

Every case is a clear error or a correct, flagged result: NaN is never scored as safe.
"""

import math

import pytest
import torch

from abnet._errors import NonFiniteLossError
from abnet.cli import main
from abnet.data import select_test_trajectory
from abnet.envs import Robot2D
from abnet.eval import InputNoise, evaluate
from abnet.eval._driving import image_noise
from abnet.experts import generate_dataset
from abnet.models import build_policy
from abnet.tasks import get_task
from abnet.train._loop import Split, TrainConfig, fit

HIDDEN = (8, 8)


@pytest.fixture(scope="module")
def robot():
    env = Robot2D()
    data = generate_dataset(env, n_trajectories=2, steps=30, seed=0)
    return env, data, select_test_trajectory(data)


def _policy(name, env, seed=0, heads=None):
    torch.manual_seed(seed)
    return build_policy(name, get_task("robot2d").hocbf(env), env.obs_dim, hidden=HIDDEN,
                        heads=heads)


@pytest.mark.parametrize("level", [math.nan, math.inf, -math.inf, -0.1, "0.1", True])
def test_noise_level_must_be_finite_and_non_negative(level):
    with pytest.raises(ValueError, match="level must be a non-negative number and finite"):
        InputNoise(level)


@pytest.mark.parametrize("level", [math.nan, math.inf, -1.0])
def test_driving_image_noise_level_must_be_finite(level):
    frames = torch.rand(2, 3, 4, 5)
    with pytest.raises(ValueError, match="level must be a non-negative number and finite"):
        image_noise(frames, level, copies=2)


@pytest.mark.parametrize("runs", [0, -3, 2.5, True])
def test_runs_must_be_a_positive_int(robot, runs):
    env, data, test = robot
    with pytest.raises(ValueError, match=r"runs must be a positive int, got"):
        evaluate(_policy("e2e", env), env, test, data.input_stats(), runs=runs)


@pytest.mark.parametrize(("setting", "error", "fragment"), [
    ({"goal_tol": math.nan}, ValueError, "goal_tol must be a finite number > 0, got nan"),
    ({"goal_tol": -1.0}, ValueError, "goal_tol must be a finite number > 0, got -1.0"),
    ({"seed": "0"}, ValueError, r"seed must be an int in \[0, 2\*\*63\), got '0'"),
    ({"stats": None}, TypeError, "stats must be the NormStats the policy was trained with, "
     "got NoneType"),
], ids=["goal-tol-nan", "goal-tol-negative", "seed-str", "stats-none"])
def test_evaluate_settings(robot, setting, error, fragment):
    """goal_tol NaN / negative scored every run as not reaching its goal (exit 0); a str seed
    and stats=None were RuntimeError / AttributeError from inside."""
    env, data, test = robot
    args = {"stats": data.input_stats(), **setting}
    with pytest.raises(error, match=fragment):
        evaluate(_policy("e2e", env), env, test, args.pop("stats"), runs=1, steps=2, **args)


def test_noise_must_be_an_input_noise(robot):
    env, data, test = robot
    with pytest.raises(TypeError, match="noise must be an InputNoise .*got float"):
        evaluate(_policy("e2e", env), env, test, data.input_stats(), runs=2, noise=0.1)


def test_nan_weights_are_diverged_crashed_runs(robot):
    env, data, test = robot
    policy = _policy("e2e", env)
    with torch.no_grad():
        next(policy.parameters()).fill_(math.nan)
    res = evaluate(policy, env, test, data.input_stats(), runs=3, steps=5)
    m = res.metrics
    assert m.diverged_rate == 1.0 and m.crash_rate == 1.0
    assert m.safety == -math.inf and not m.safety >= 0
    assert m.goal_rate == 0.0


@pytest.mark.parametrize("name", ["e2e"])
def test_a_huge_learning_rate_stops_training(robot, name, tmp_path):
    """lr = 1e30 is finite (lr = inf is refused by TrainConfig) but diverges at once."""
    env, data, _ = robot
    split = Split(x=data.states.float(), z=data.input_stats().normalize(data.inputs).float(),
                  u=data.labels.float())
    with pytest.raises(NonFiniteLossError, match=r"not finite \(.*\) in epoch 1, batch \d+: "
                       "training stopped") as err:
        fit(_policy(name, env), split, out=tmp_path,
            config=TrainConfig(epochs=1, batch_size=16, lr=1e30, progress=False))
    assert err.value.epoch == 1
    assert not (tmp_path / "checkpoint.pt").exists()  # nothing diverged is saved


def test_nan_training_data_stops_training(robot):
    env, data, _ = robot
    z = data.input_stats().normalize(data.inputs).float()
    z[5, 0] = math.nan
    split = Split(x=data.states.float(), z=z, u=data.labels.float())
    with pytest.raises(NonFiniteLossError, match=r"the training loss is not finite \(nan\)"):
        fit(_policy("e2e", env), split,
            config=TrainConfig(epochs=1, batch_size=len(split), progress=False))


def test_cli_huge_learning_rate_is_one_error_line(tmp_path, capsys):
    code = main(["train", "robot2d", "--model", "e2e", "--epochs", "1", "--trajectories", "2",
                 "--lr", "1e30", "--out", str(tmp_path / "run"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("error: the training loss is not finite (nan) in epoch 1")
    assert err.count("\n") == 1
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "run"
    assert main(["train", "robot2d", "--model", "e2e", "--epochs", "1", "--trajectories", "2",
                 "--out", str(out), "--no-progress"]) == 0
    return out


@pytest.mark.parametrize(("noise", "message"), [
    ("nan", "argument --noise: expected a finite number >= 0, got nan"),
    ("inf", "argument --noise: expected a finite number >= 0, got inf"),
    ("-0.5", "argument --noise: expected a finite number >= 0, got -0.5"),
    ("1e300", "noise level 1e+300 makes the model input non-finite in torch.float32"),
])
def test_cli_eval_refuses_bad_noise(checkpoint, capsys, noise, message):
    capsys.readouterr()
    try:  # refused by the parser (SystemExit 2) or by the evaluation (status 2)
        code = main(["eval", "robot2d", "--checkpoint", str(checkpoint), "--runs", "2",
                     "--steps", "3", f"--noise={noise}"])
    except SystemExit as stop:
        code = stop.code
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and err.count("\n") == 1


def test_the_model_never_sees_a_diverged_state(robot):
    env, data, test = robot

    class Strict(torch.nn.Module):
        """Outputs NaN for run 0 from step 2 on; refuses non-finite states like a QP layer."""

        input_copies = 1

        def __init__(self):
            super().__init__()
            self.dummy = torch.nn.Parameter(torch.zeros(1, dtype=torch.float64))
            self.t = 0

        def forward(self, x, z):
            if not bool(torch.isfinite(x).all()):
                raise ValueError("x must be finite")
            u = torch.zeros(x.shape[0], 2, dtype=x.dtype)
            if self.t >= 2:
                u[0] = math.nan
            self.t += 1
            return u

    res = evaluate(Strict(), env, test, data.input_stats(), runs=3, steps=6,
                   noise=InputNoise(0.0))
    assert res.metrics.diverged_rate == pytest.approx(1 / 3)
    assert bool(torch.isnan(res.states[-1, 0]).all())  # the simulation itself went on


def test_driving_nan_weights_are_diverged_crashes_not_passes():
    from abnet.eval._driving import closed_loop_driving
    from abnet.models import build_driving_model

    torch.manual_seed(0)
    model = build_driving_model("v-e2e")
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(math.nan)
    m = closed_loop_driving(model, runs=2, steps=3).metrics
    assert m["diverged_rate"] == 1.0 and m["crash_rate"] == 1.0 and m["pass_rate"] == 0.0
    assert m["safety"] == -math.inf and m["safety_at_steps"] == -math.inf


def test_cli_eval_refuses_a_checkpoint_of_nan_weights(checkpoint, tmp_path, capsys):
    from abnet.train import load_checkpoint, save_checkpoint

    state = load_checkpoint(checkpoint)
    for value in state["model_state"].values():
        if value.is_floating_point():
            value.fill_(math.nan)
    bad = tmp_path / "nan"
    bad.mkdir()
    save_checkpoint(state, bad / "checkpoint.pt")
    capsys.readouterr()
    assert main(["eval", "robot2d", "--checkpoint", str(bad), "--test-data",
                 str(checkpoint / "data.npz"), "--runs", "2", "--steps", "3"]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1
    assert captured.err.startswith(f"error: checkpoint {bad / 'checkpoint.pt'}: model_state[")
    assert "non-finite values" in captured.err
