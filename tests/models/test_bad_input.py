"""Bad model options: each value is taken as its declared type or refused, naming it."""

import numpy as np
import pytest

from abnet.models import build_policy, check_option
from abnet.tasks import get_task


def _build(model, **options):
    t = get_task("robot2d")
    env = t.make_env()
    return build_policy(model, t.hocbf(env), env.obs_dim, hidden=(8,), heads=2,
                        options=options)


@pytest.mark.parametrize(
    ("model", "options", "fragment"),
    [
        ("bnet-up", {"learn_H": "False"}, "learn_H='False' of model 'bnet-up': expected a bool"),
        ("bnet-up", {"learn_H": 0}, "learn_H=0 of model 'bnet-up': expected a bool"),
        ("bnet-up", {"penalty_scale": True}, "penalty_scale=True"),
        ("bnet-up", {"penalty_scale": "4"}, "expected a float, got str"),
        ("bnet-up", {"grid": 64.0}, "grid=64.0 of model 'bnet-up': expected an int"),
        ("e2e-mcd", {"dropout": None}, "dropout=None"),
        ("abnet", {"aux": [1.0]}, "aux=[1.0]"),
        ("bnet-up", {"dropout": 0.1}, "unknown option(s) ['dropout'] for model 'bnet-up'"),
    ],
    ids=["bool-str", "bool-int", "float-bool", "float-str", "int-float", "float-none",
         "float-list", "unknown"],
)
def test_option_of_the_wrong_type(model, options, fragment):
    with pytest.raises(ValueError) as err:
        _build(model, **options)
    assert fragment in str(err.value)


def test_learn_h_reaches_the_network():
    # learned H adds parameters: the option is read as given, not as bool("False")
    sizes = {flag: sum(p.numel() for p in _build("bnet-up", learn_H=flag).parameters())
             for flag in (False, True, np.bool_(False))}
    assert sizes[False] == sizes[np.bool_(False)] < sizes[True]
    assert _build("bnet-up", learn_H=np.bool_(True)).options["learn_H"] is True
    assert _build("bnet-up", penalty_scale=2).options["penalty_scale"] == 2.0


@pytest.mark.parametrize(
    ("value", "default", "expected"),
    [("False", False, False), ("false", True, False), ("0", True, False), (0, True, False),
     ("True", False, True), ("true", False, True), ("1", False, True), (1, False, True),
     ("2.5", 1.0, 2.5), (3, 1.0, 3.0), ("64", 1, 64)],
)
def test_command_line_text(value, default, expected):
    got = check_option("m", "k", value, default, text=True)
    assert got == expected and type(got) is type(default)


@pytest.mark.parametrize(("value", "default"),
                         [("yes", False), (2, False), (0.5, False), (True, 1.0), ("x", 1.0),
                          (True, 1), ("1.5", 1)])
def test_command_line_text_refused(value, default):
    with pytest.raises(ValueError, match="option k="):
        check_option("m", "k", value, default, text=True)


@pytest.mark.parametrize(
    ("model", "options", "fragment"),
    [
        ("dfb", {"penalty": -1.0}, "penalty=-1.0 of model 'dfb': expected a number > 0"),
        ("dfb", {"penalty": float("nan")}, "penalty=nan of model 'dfb': expected a finite"),
        ("abnet", {"aux": float("inf")}, "aux=inf of model 'abnet': expected a finite"),
        ("abnet", {"aux": -0.5}, "aux=-0.5 of model 'abnet': expected a number >= 0"),
        ("bnet-up", {"grid": -3}, "grid=-3 of model 'bnet-up': expected in [0, 1e+06]"),
        ("bnet-up", {"grid": 10**9}, "grid=1000000000 of model 'bnet-up': expected in"),
        ("e2e-mcd", {"dropout": 1.0}, "dropout=1.0 of model 'e2e-mcd': expected in [0, 1)"),
    ],
    ids=["negative-gain", "nan-gain", "inf-aux", "negative-aux", "negative-grid", "huge-grid",
         "dropout-one"],
)
def test_option_out_of_range(model, options, fragment):
    # these built a model before (a negative DFB gain turns the barrier condition around)
    with pytest.raises(ValueError) as err:
        _build(model, **options)
    assert fragment in str(err.value)


@pytest.mark.parametrize(
    ("options", "fragment"),
    [
        ({"batch_norm": "no"}, "batch_norm='no' of model 'bnet': expected a bool"),
        ({"constant_lower": "False"}, "constant_lower='False' of model 'bnet': expected a bool"),
        ({"dropout": "0.2x"}, "dropout='0.2x' of model 'bnet': expected a float"),
        ({"dropout": float("nan")}, "dropout=nan of model 'bnet': expected a finite number"),
        ({"aux": -1}, "aux=-1.0 of model 'bnet': expected a number >= 0"),
        ({"lane_margin": -0.5}, "lane_margin=-0.5 of model 'bnet': expected a number >= 0"),
        ({"target_loc": [1, 2, 3]}, "target_loc=[1, 2, 3] of model 'bnet': expected a list of 2"),
        ({"image_shape": [45.5, 155]}, "image_shape=45.5 of model 'bnet': expected an int"),
        ({"lower_floor": "abc"}, "lower_floor='abc' of model 'bnet': expected float or"),
        ({"formulation": "foo"}, "formulation must be one of ('targets', 'direct')"),
        ({"camera": {"fov": 1}}, "unexpected keyword argument 'fov'"),
        ({"members": 3}, "option members of model 'bnet' is set by the training itself"),
        ({"dropuot": 0.1}, "option dropuot: not an option of model 'bnet'; its options: aux,"),
    ],
    ids=["bool-word", "bool-text", "float-word", "nan", "negative", "negative-margin",
         "tuple-length", "int-float", "union", "choice", "camera", "set-by-training",
         "unknown"],
)
def test_driving_option_refused(options, fragment):
    from abnet.models import check_driving_options

    with pytest.raises(ValueError) as err:
        check_driving_options("bnet", options)
    assert fragment in str(err.value) and "\n" not in str(err.value)


def test_driving_options_as_declared_types():
    from abnet.models import DrivingModelConfig, check_driving_options

    got = check_driving_options("bnet", {"batch_norm": "false", "aux": 1, "lane_margin": None,
                                         "target_loc": [1, 2], "loss_scale": "std",
                                         "lower_floor": [[0.5], [0.25]]}, text=True)
    assert got == {"batch_norm": False, "aux": 1.0, "lane_margin": None,
                   "target_loc": (1.0, 2.0), "loss_scale": "std",
                   "lower_floor": ((0.5,), (0.25,))}
    assert type(got["aux"]) is float and got["batch_norm"] is False
    with pytest.raises(ValueError, match="batch_norm='false'"):  # text words only from the CLI
        check_driving_options("bnet", {"batch_norm": "false"})
    assert DrivingModelConfig(kind="bnet", members=1, **{k: v for k, v in got.items()
                                                          if k != "loss_scale"}).batch_norm is False


def test_constant_lower_option_makes_the_lower_penalties_independent_of_the_input():
    import torch

    t = get_task("robot2d")
    env = t.make_env()
    torch.manual_seed(0)
    policy = _build("abnet", constant_lower=True)
    default = _build("abnet")
    assert policy.options["constant_lower"] is True and default.options["constant_lower"] is False
    x = env.initial_state(4)
    z = torch.randn(4, env.obs_dim, dtype=torch.float32)
    _, info = policy.net(x.float(), z, return_info=True)
    _, info_other = policy.net(x.float(), z * 3 + 1, return_info=True)
    torch.testing.assert_close(info.lower, info_other.lower)
    _, d1 = default.net(x.float(), z, return_info=True)
    _, d2 = default.net(x.float(), z * 3 + 1, return_info=True)
    assert not torch.allclose(d1.lower, d2.lower)
    with pytest.raises(ValueError, match="constant_lower='yes' of model 'abnet'"):
        _build("abnet", constant_lower="yes")


def test_input_subsets_hide_one_feature_from_each_head():
    import torch

    t = get_task("robot2d")
    env = t.make_env()
    torch.manual_seed(0)
    policy = _build("abnet", input_subsets=True)  # 2 heads, 5 features
    assert policy.input_mask.tolist() == [[0, 1, 1, 1, 1], [1, 0, 1, 1, 1]]
    assert "input_mask" not in policy.state_dict()
    x = env.initial_state(3).float()
    z = torch.randn(3, env.obs_dim)
    out = policy.act(x, z)
    # head 0 does not see feature 0, head 1 does; the lower branch sees all
    z0 = z.clone()
    z0[:, 0] += 5.0
    moved = policy.act(x, z0)
    assert torch.equal(out.info.outputs[0], moved.info.outputs[0])
    assert not torch.equal(out.info.outputs[1], moved.info.outputs[1])
    assert not torch.equal(out.info.lower, moved.info.lower)
    per_head = policy.net(x, z.expand(2, -1, -1) * policy.input_mask[:, None, :], z_lower=z)
    torch.testing.assert_close(out.u, per_head)
    # TrainedPolicy.control (its fast path calls the net itself) masks the heads too
    from abnet.data import NormStats
    from abnet.train import TrainedPolicy

    tp = TrainedPolicy(policy.eval(), t, NormStats(torch.zeros(5, dtype=torch.float64),
                                                   torch.ones(5, dtype=torch.float64)), {})
    state, goal = env.initial_state(3), torch.zeros(3, 1, dtype=torch.float64)
    obs = env.observation(state, goal).float()
    with torch.no_grad():
        expected = policy.act(state.float(), obs).u
    torch.testing.assert_close(tp.control(state, goal), expected)
    torch.testing.assert_close(tp.control(state, goal, return_info=True)[0], expected)
    one = build_policy("bnet", t.hocbf(env), env.obs_dim, hidden=(8,), heads=1,
                       options={"input_subsets": True})
    assert one.input_mask is None  # one head sees everything
