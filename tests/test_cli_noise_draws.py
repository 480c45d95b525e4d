"""``--noise-draws {shared,per-member}`` of ``abnet eval`` and ``abnet reproduce``."""

import json
from types import SimpleNamespace

import pytest

import abnet.eval
import abnet.eval._driving
import abnet.reproduce
from abnet.cli import NOISE_DRAWS, main
from abnet.data._noise import NOISE_DRAWS as LIBRARY_NOISE_DRAWS


def test_the_cli_offers_the_librarys_processes():
    assert NOISE_DRAWS == LIBRARY_NOISE_DRAWS


@pytest.mark.parametrize(("flags", "shared"), [((), True), (("--noise-draws", "shared"), True),
                                               (("--noise-draws", "per-member"), False)])
def test_eval_robot_noise_draws_reach_the_evaluation(monkeypatch, tmp_path, capsys, flags,
                                                     shared):
    seen = []
    real = abnet.eval.evaluate

    def record(*args, **kwargs):
        seen.append(kwargs["noise"])
        return real(*args, **kwargs)

    monkeypatch.setattr(abnet.eval, "evaluate", record)
    js = tmp_path / "m.json"
    assert main(["eval", "robot2d", "--checkpoint", "pretrained:robot2d/abnet-10", "--runs", "2",
                 "--steps", "3", "--json", str(js), *flags]) == 0
    assert [noise.shared for noise in seen] == [shared]
    report = json.loads(js.read_text())
    assert report["shared_noise"] is shared
    assert report["noise_members"] == ("shared" if shared else "per member")
    process = "one draw per step for the whole model" if shared else "one draw per member"
    assert f"noise 0.1 uniform, {process}:" in capsys.readouterr().out


@pytest.mark.parametrize(("flags", "shared"), [((), True),
                                               (("--noise-draws", "per-member"), False)])
def test_eval_driving_noise_draws_reach_the_evaluation(monkeypatch, tmp_path, capsys, flags,
                                                       shared):
    seen = []

    def record(checkpoint, **kwargs):
        seen.append(kwargs)
        metrics = {"label": "BNet-UP", "members": 3, "diverged_rate": 0.0, "crash_rate": 0.0,
                   "pass_rate": 1.0, "safety": 1.0, "conservativeness_mean": 2.0,
                   "conservativeness_std": 0.5, "u1_uncertainty": 0.1, "u2_uncertainty": 0.2,
                   "noise_draws": 1 if kwargs["shared_noise"] else 3}
        return SimpleNamespace(metrics=metrics)

    monkeypatch.setattr(abnet.eval._driving, "evaluate_driving", record)
    assert main(["eval", "driving", "--checkpoint", str(tmp_path / "m"), "--noise", "0.5",
                 *flags]) == 0
    assert [kw["shared_noise"] for kw in seen] == [shared]
    process = "one draw per step for the whole model" if shared else "one draw per member"
    assert f"image noise 0.5, {process}:" in capsys.readouterr().out


@pytest.mark.parametrize(("flags", "value"), [((), None), (("--noise-draws", "shared"), "shared"),
                                              (("--noise-draws", "per-member"), "per-member")])
@pytest.mark.parametrize("task", ["robot2d", "driving"])
def test_reproduce_noise_draws_reach_the_plan(monkeypatch, tmp_path, task, flags, value):
    seen = []
    monkeypatch.setattr(abnet.reproduce, "reproduce",
                        lambda task, **kwargs: seen.append((task, kwargs)))
    assert main(["reproduce", task, "--out", str(tmp_path / "r"), *flags]) == 0
    assert [(t, kw["noise_draws"]) for t, kw in seen] == [(task, value)]


@pytest.mark.parametrize("command", [["eval", "robot2d", "--checkpoint", "x"],
                                     ["reproduce", "robot2d"]])
def test_other_noise_draws_are_refused(capsys, command):
    for extra in (["--noise-draws", "per-head"], ["--shared-noise"]):  # (the flag replaced)
        with pytest.raises(SystemExit) as exit_info:
            main([*command, *extra])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1, err
        assert ("--noise-draws: invalid choice: 'per-head'" in err and "'per-member'" in err
                if extra[0] == "--noise-draws" else "unrecognized arguments: --shared-noise" in err)
