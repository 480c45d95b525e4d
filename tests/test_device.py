"""Devices: ``resolve_device``, ``--device``, and tensors that follow their inputs' device.

This machine may have no GPU. The follow-the-inputs tests run the library with CPU inputs
while torch's default device is ``meta``: a tensor the library creates without taking the
device of its inputs lands on ``meta``, and the first operation that mixes it with a CPU
tensor raises (or a result comes back on ``meta``). The CUDA tests run only with CUDA.
"""

from __future__ import annotations

import contextlib
import math
import sys

import pytest
import torch

from abnet._device import device_option, resolve_device
from abnet.cli import build_parser, main
from abnet.data import select_test_trajectory
from abnet.eval import InputNoise, evaluate
from abnet.experts import CBFQPExpert, generate_dataset
from abnet.models import build_policy
from abnet.qp import solve_qp
from abnet.tasks import get_task
from abnet.train import load_policy, to_split, train
from abnet.train._loop import TrainConfig, fit

CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
CPU = torch.device("cpu")


def _clear_caches():
    """Empty the library's cached constant tables (so that they are built again inside)."""
    for name, module in list(sys.modules.items()):
        if name.startswith("abnet."):
            for value in list(vars(module).values()):
                if callable(getattr(value, "cache_clear", None)):
                    value.cache_clear()


@contextlib.contextmanager
def elsewhere(*hocbfs):
    """torch's default device is ``meta`` inside (tensors without a device go there)."""
    _clear_caches()
    for hocbf in hocbfs:
        hocbf._cache.clear()
    with torch.device("meta"):
        yield


def _on_cpu(*values):
    for v in values:
        assert v.device == CPU, f"a result on {v.device}, not on its inputs' cpu"


# --------------------------------------------------------------------------- resolve_device
def test_resolve_device_spellings():
    assert resolve_device("cpu") == CPU
    assert resolve_device(torch.device("cpu")) == CPU
    assert resolve_device(" CPU ") == CPU
    assert resolve_device("auto") == (torch.device("cuda", torch.cuda.current_device())
                                      if CUDA else CPU)
    assert resolve_device(None) == CPU  # the Python API stays on the CPU unless asked
    for bad in ("gpu", "cuda:", "cuda:x", "cpu:1", "auto:0", "mps", "", "cuda:-1"):
        with pytest.raises(ValueError, match="--device must be 'auto', 'cpu', 'cuda'"):
            resolve_device(bad, name="--device")
    with pytest.raises(ValueError, match="device must be"):
        resolve_device(3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="device must be"):
        resolve_device(torch.device("meta"))


@pytest.mark.skipif(CUDA, reason="the message for a machine without CUDA")
def test_cuda_without_cuda_is_one_clear_error():
    for spec in ("cuda", "cuda:0", torch.device("cuda", 1)):
        with pytest.raises(ValueError, match=r"--device cuda.*sees no CUDA device.*cpu or auto"):
            resolve_device(spec, name="--device")


@needs_cuda
def test_cuda_index_beyond_the_devices():
    n = torch.cuda.device_count()
    assert resolve_device(f"cuda:{n - 1}") == torch.device("cuda", n - 1)
    with pytest.raises(ValueError, match=f"there are {n} CUDA device"):
        resolve_device(f"cuda:{n}")


def test_device_option_parses_and_refuses():
    assert device_option("cuda:1") == "cuda:1"
    assert device_option("Auto") == "auto"
    with pytest.raises(Exception, match="expected auto, cpu, cuda or cuda:N"):
        device_option("tpu")


@pytest.mark.parametrize("command", [
    ["train", "robot2d", "--model", "bnet", "--out", "x"],
    ["eval", "robot2d", "--checkpoint", "x"],
    ["reproduce", "robot2d"],
    ["export", "--checkpoint", "x", "--format", "pt2", "--out", "x.pt2"],
])
def test_every_command_takes_device(command, capsys):
    args = build_parser().parse_args([*command, "--device", "cpu"])
    assert args.device == "cpu"
    default = "cpu" if command[0] == "export" else "auto"
    assert build_parser().parse_args(command).device == default
    with pytest.raises(SystemExit) as err:
        build_parser().parse_args([*command, "--device", "gpu"])
    assert err.value.code == 2
    line = capsys.readouterr().err.strip()
    assert "\n" not in line and "--device" in line and "'gpu'" in line


@pytest.mark.skipif(CUDA, reason="the message for a machine without CUDA")
def test_cli_cuda_without_cuda(tmp_path, capsys):
    code = main(["train", "robot2d", "--model", "bnet", "--out", str(tmp_path / "r"),
                 "--epochs", "1", "--device", "cuda", "--no-progress"])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --device cuda") and "\n" not in err
    assert not (tmp_path / "r" / "checkpoint.pt").exists()


# ----------------------------------------------------------------- tensors follow the inputs
@pytest.fixture(scope="module")
def robot():
    task = get_task("robot2d")
    env = task.make_env()
    hocbf = task.hocbf(env)
    data = generate_dataset(env, n_trajectories=2, steps=12, seed=0)
    torch.manual_seed(0)
    policy = build_policy("abnet", hocbf, env.obs_dim, hidden=(8, 8), heads=2)
    return task, env, hocbf, data, policy


@pytest.mark.parametrize("native", ["1", "0"])
@pytest.mark.parametrize("shape", [(2, 3, False), (2, 5, True), (3, 4, False), (3, 4, True)])
def test_solve_qp_follows_its_inputs(monkeypatch, native, shape):
    monkeypatch.setenv("ABNET_NATIVE", native)
    q, m, with_h = shape
    g = torch.Generator().manual_seed(q * 10 + m)
    kw = {"dtype": torch.float64, "device": "cpu", "generator": g}
    F = torch.randn(6, q, **kw).requires_grad_()
    A = torch.randn(6, m, q, **kw).requires_grad_()
    b = torch.rand(6, m, **kw).requires_grad_()
    L = torch.randn(6, q, q, **kw)
    H = (L @ L.mT + q * torch.eye(q, dtype=torch.float64, device="cpu")) if with_h else None
    with elsewhere():
        u, info = solve_qp(H, F, A, b, return_info=True)
        u.sum().backward()
        u2, _ = solve_qp(H, F, A, -b.detach() - 5.0, return_info=True)  # relaxed rows
    _on_cpu(u, info.feasible, info.max_violation, info.active, F.grad, A.grad, b.grad, u2)
    ref, _ = solve_qp(H, F, A, b, return_info=True)
    torch.testing.assert_close(u, ref, rtol=0, atol=0)


@pytest.mark.parametrize("native", ["1", "0"])
def test_closed_loop_follows_its_inputs(monkeypatch, robot, native):
    monkeypatch.setenv("ABNET_NATIVE", native)
    task, env, hocbf, data, policy = robot
    test = select_test_trajectory(data)
    stats = data.input_stats()
    kw = {"runs": 3, "noise": InputNoise(0.1), "seed": 0, "steps": 6, "overtime": 0.5}
    with elsewhere(hocbf):
        res = evaluate(policy, env, test, stats, **kw)
    _on_cpu(res.states, res.controls, res.barrier, res.goal_distance)
    ref = evaluate(policy, env, test, stats, **kw)
    torch.testing.assert_close(res.states, ref.states, rtol=0, atol=0)


@pytest.mark.parametrize("name", ["e2e", "e2e-mcd", "e2e-dr", "dfb", "bnet-up", "abnet-sc"])
def test_every_model_closed_loop_follows_its_inputs(robot, name):
    task, env, hocbf, data, _ = robot
    torch.manual_seed(0)
    policy = build_policy(name, hocbf, env.obs_dim, hidden=(8, 8), heads=3)
    test = select_test_trajectory(data)
    kw = {"runs": 2, "noise": InputNoise(0.1, "gaussian"), "seed": 0, "steps": 4}
    with elsewhere(hocbf):
        res = evaluate(policy, env, test, data.input_stats(), **kw)
    _on_cpu(res.states, res.controls)
    ref = evaluate(policy, env, test, data.input_stats(), **kw)
    torch.testing.assert_close(res.controls, ref.controls, rtol=0, atol=0)


@pytest.mark.parametrize("native", ["1", "0"])
def test_model_hocbf_and_expert_follow_their_inputs(monkeypatch, robot, native):
    monkeypatch.setenv("ABNET_NATIVE", native)
    task, env, hocbf, data, policy = robot
    x = env.initial_state(4)
    goal = env.sample_goals(4, generator=torch.Generator().manual_seed(1))
    z = env.observation(x, goal).float()
    expert = CBFQPExpert(env)
    with elsewhere(hocbf, expert.hocbf):
        u, info = policy.net(x.float(), z, return_info=True)
        terms = hocbf.terms(x, torch.ones(4, 1, 1, dtype=torch.float64, device="cpu"))
        A, b = hocbf.rows(terms, torch.ones(4, 1, dtype=torch.float64, device="cpu"))
        u_star = expert(x, goal)
        nxt, step = env.step(x, u_star)
        obs = env.observation(nxt, goal)
        loss = policy.training_loss(x.float(), z, u_star.float())
        loss.backward()
    _on_cpu(u, info.u_heads, info.top, A, b, u_star, nxt, step.barrier, obs, loss)
    assert all(p.grad is None or p.grad.device == CPU for p in policy.parameters())


def test_a_training_epoch_follows_its_inputs(robot):
    task, env, hocbf, data, _ = robot
    stats = data.input_stats()
    split = to_split(data.with_stats(stats), stats)
    config = TrainConfig(epochs=1, batch_size=8, seed=0, progress=False)
    torch.manual_seed(0)
    ref = build_policy("abnet", hocbf, env.obs_dim, hidden=(8, 8), heads=2)
    torch.manual_seed(0)
    model = build_policy("abnet", hocbf, env.obs_dim, hidden=(8, 8), heads=2)
    with elsewhere(hocbf):
        got = fit(model, split, config=config)
    want = fit(ref, split, config=config)
    assert got.history[0]["train_loss"] == want.history[0]["train_loss"]
    for p, r in zip(model.parameters(), ref.parameters(), strict=True):
        assert p.device == CPU
        torch.testing.assert_close(p, r, rtol=0, atol=0)


@pytest.mark.parametrize("name", ["e2e-mcd", "dfb", "bnet-up", "abnet-sc"])
def test_manipulator_models_and_expert_follow_their_inputs(monkeypatch, name):
    monkeypatch.setenv("ABNET_NATIVE", "0")
    task = get_task("manipulator")
    env = task.make_env()
    hocbf = task.hocbf(env)
    torch.manual_seed(0)
    policy = build_policy(name, hocbf, env.obs_dim, hidden=(8, 8), heads=3).eval()
    gen = torch.Generator().manual_seed(0)
    x = env.initial_state(4, generator=gen)
    goal = env.sample_goals(4, generator=gen)
    z = env.observation(x, goal).float()
    expert = CBFQPExpert(env)
    with elsewhere(hocbf, expert.hocbf):
        u_star = expert(x, goal)
        nxt, _ = env.step(x, u_star)
        u = policy(x.float(), z)
        loss = policy.training_loss(x.float(), z, u_star.float())
        loss.backward()
        data = generate_dataset(env, n_trajectories=2, steps=3, seed=0)
    _on_cpu(u_star, nxt, u, loss, data.states, data.labels, data.inputs)


def test_fit_moves_a_split_to_the_models_device(robot):
    task, env, hocbf, data, _ = robot
    stats = data.input_stats()
    split = to_split(data.with_stats(stats), stats)
    assert split.to("cpu") is split
    moved = split.to(torch.device("meta"))
    assert moved.x.device.type == "meta" and moved.u.shape == split.u.shape


def test_train_and_load_policy_take_a_device(tmp_path, robot):
    task, env, hocbf, data, _ = robot
    trained = train("robot2d", "bnet", data=data, epochs=1, out=tmp_path / "run",
                    progress=False, device="cpu")
    assert next(trained.policy.parameters()).device == CPU
    again = load_policy(tmp_path / "run", device=torch.device("cpu"))
    assert next(again.policy.parameters()).device == CPU
    with pytest.raises(ValueError, match="device must be 'auto', 'cpu'"):
        load_policy(tmp_path / "run", device="gpu")
    with pytest.raises(ValueError, match="device must be 'auto', 'cpu'"):
        train("robot2d", "bnet", data=data, epochs=1, progress=False, device="tpu")


# ------------------------------------------------------------------------------ on CUDA
@pytest.fixture(scope="module")
def cuda_run(tmp_path_factory, robot):
    task, env, hocbf, data, _ = robot
    out = tmp_path_factory.mktemp("cuda") / "run"
    trained = train("robot2d", "abnet", heads=2, data=data, epochs=1, out=out,
                    progress=False, device="cuda")
    return out, trained


@needs_cuda
def test_train_one_epoch_on_cuda(cuda_run):
    out, trained = cuda_run
    assert next(trained.policy.parameters()).device.type == "cuda"
    assert math.isfinite(trained.result.history[0]["train_loss"])
    on_cpu = load_policy(out)  # a checkpoint written on CUDA loads on the CPU
    assert next(on_cpu.policy.parameters()).device == CPU


@needs_cuda
def test_closed_loop_on_cuda_equals_the_cpu(cuda_run, robot):
    out, _ = cuda_run
    _, env, _, data, _ = robot
    gpu = load_policy(out, device="cuda")
    cpu = load_policy(out, device="cpu")
    assert next(gpu.policy.parameters()).device.type == "cuda"
    test = select_test_trajectory(data)
    kw = {"runs": 4, "noise": InputNoise(0.1), "seed": 0, "steps": 10}
    a = evaluate(gpu.policy, env, test, gpu.stats, **kw)
    b = evaluate(cpu.policy, env, test, cpu.stats, **kw)
    assert a.states.device == CPU and a.controls.device == CPU  # the simulator's device
    torch.testing.assert_close(a.controls, b.controls, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(a.states, b.states, rtol=1e-4, atol=1e-5)
    state, goal = test.x0.expand(3, -1), test.goal.expand(3, -1)
    u_gpu, info = gpu.control(state, goal, return_info=True)  # CPU inputs move to the policy
    assert u_gpu.device.type == "cuda" and info.feasible.device.type == "cuda"
    torch.testing.assert_close(u_gpu.cpu(), cpu.control(state, goal), rtol=1e-4, atol=1e-5)


@needs_cuda
@pytest.mark.parametrize("device", ["cpu", "cuda"])
def test_export_from_a_cuda_model(tmp_path, cuda_run, device):
    from abnet.train import export_policy, load_exported

    _, trained = cuda_run  # the policy is on CUDA
    path, info = export_policy(trained, tmp_path / "p.pt2", format="pt2", check=200,
                               device=device)
    assert info.checked == 200 and info.max_error <= 1e-6
    run = load_exported(path)
    state = torch.zeros(2, 4, dtype=torch.float64, device=device)
    goal = torch.zeros(2, 1, dtype=torch.float64, device=device)
    u, feasible = run(state, goal)
    assert u.device.type == device and u.shape == (2, 2)


def test_feasibility_and_lower_floor_follow_their_inputs(robot):
    from abnet.cbf import check_feasibility

    task, env, hocbf, data, _ = robot
    states = data.states[:16]
    want, _ = check_feasibility(hocbf, states, lower=1.0, top=1.0)
    with elsewhere(hocbf):
        frac, info = check_feasibility(hocbf, states, lower=1.0, top=1.0)
    _on_cpu(frac, info.inside, info.feasible, info.violation, info.worst)
    assert torch.equal(frac, want) or (frac.isnan() and want.isnan())


def test_noise_is_drawn_where_the_generator_is():
    obs = torch.rand(5, 3, dtype=torch.float64, device="cpu") + 1.0
    mean, std = obs.mean(0), obs.std(0)
    for mode in ("uniform", "gaussian"):
        noise = InputNoise(0.2, mode)
        want = noise.apply(obs, mean, std, 2, torch.Generator().manual_seed(3))
        with torch.device("meta"):
            got = noise.apply(obs, mean, std, 2, torch.Generator().manual_seed(3))
        assert got.device == CPU
        torch.testing.assert_close(got, want, rtol=0, atol=0)


@pytest.mark.parametrize("command", [
    ["train", "driving", "--model", "bnet", "--out", "OUT"],
    ["eval", "driving", "--checkpoint", "OUT"],
    ["reproduce", "driving", "--out", "OUT"],
])
def test_driving_runs_on_the_cpu(tmp_path, capsys, command):
    argv = [str(tmp_path / "x") if a == "OUT" else a for a in command]
    assert main([*argv, "--device", "cuda:0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --device cuda:0: the driving task runs on the CPU")
    assert "\n" not in err and not any(tmp_path.iterdir())


def _loose_tensors(module):
    """Tensors held by ``module`` or its children outside parameters and buffers."""
    found = []
    for name, sub in module.named_modules():
        for key, value in vars(sub).items():
            if isinstance(value, torch.Tensor) and not isinstance(value, torch.nn.Parameter):
                found.append(f"{name or type(module).__name__}.{key}")
    return found


@pytest.mark.parametrize("task_name", ["robot2d", "manipulator"])
def test_model_to_moves_every_tensor(task_name):
    """``policy.to(device)`` moves all the model's tensors: none is a plain attribute."""
    from abnet.models import model_names

    task = get_task(task_name)
    env = task.make_env()
    hocbf = task.hocbf(env)
    for name in model_names():
        policy = build_policy(name, hocbf, env.obs_dim, hidden=(4, 4),
                              heads=1 if name == "bnet" else 2)
        assert _loose_tensors(policy) == [], name
        moved = policy.to(torch.device("meta"))
        assert {t.device.type for t in moved.state_dict().values()} == {"meta"}, name


def test_data_splits_follow_their_inputs(robot):
    from abnet.data import merge_every, split_every, split_trajectories

    data = robot[3]
    with elsewhere():
        a, b = split_every(data, 3)
        merged = merge_every(a, b, 3)
        c, d = split_trajectories(data, 0.5, seed=1)
        test = select_test_trajectory(data, goal=[0.5])
        stats = data.input_stats()
    for part in (a, b, merged, c, d):
        _on_cpu(part.states, part.inputs, part.labels, part.trajectory_ids, part.time_index)
    _on_cpu(test.x0, test.labels, stats.mean, stats.std)
    assert torch.equal(merged.states, data.states)


@pytest.mark.parametrize(("kind", "members"), [("abnet-att", 2), ("bnet-up", 2), ("v-e2e", 1)])
def test_driving_model_and_closed_loop_follow_their_inputs(kind, members):
    from abnet.envs.driving import DrivingEnv
    from abnet.eval._driving import closed_loop_driving
    from abnet.models import build_driving_model

    torch.manual_seed(0)
    model = build_driving_model(kind, members=members)
    env = DrivingEnv()
    x, scenario = env.reset(2, seed=5)
    frames = env.render(x)[:, None].expand(2, 3, 3, *env.render(x).shape[2:]).contiguous()
    xs = x[:, None].expand(2, 3, 5).contiguous()
    zeros = torch.zeros(2, 3, 2, device="cpu")
    want = model.training_loss(frames, xs, scenario, zeros, zeros)
    with elsewhere():
        got = model.training_loss(frames, xs, scenario, zeros, zeros)
        run = closed_loop_driving(model, runs=2, steps=3, seed=5, noise=0.3)
    _on_cpu(got, run.states, run.controls)
    assert torch.equal(got, want)
    ref = closed_loop_driving(model, runs=2, steps=3, seed=5, noise=0.3)
    torch.testing.assert_close(run.controls, ref.controls, rtol=0, atol=0)


@pytest.mark.parametrize("native", ["1", "0"])
def test_the_safety_filter_follows_its_inputs(monkeypatch, native):
    from abnet.cbf import SafetyFilter
    from abnet.envs import Robot2D

    monkeypatch.setenv("ABNET_NATIVE", native)
    env = Robot2D()
    x = torch.tensor([[20.0, 15.0, 0.0, 2.0],  # feasible
                      [33.5, 15.0, 0.0, 8.0],  # fast at the obstacle: relaxed
                      [math.nan, 0.0, 0.0, 0.0]], dtype=torch.float64)  # the fallback
    u_nom = torch.tensor([[0.0, 5.0]], dtype=torch.float64).expand(3, 2)
    for kwargs in ({}, {"fallback": "hold", "margin": 0.5, "H": (1.0, 2.0)},
                   {"on_infeasible": "fallback"}):
        filt = SafetyFilter.from_env(env, **kwargs)
        want, _ = filt(x, u_nom)
        filt._cache.clear()
        with elsewhere(filt.hocbf):
            u, info = filt(x, u_nom)
        _on_cpu(u, info.margin, info.psi, info.feasible, info.certificate.holds)
        torch.testing.assert_close(u, want, rtol=0, atol=0)
        assert info.fallback[2] and not info.feasible[1:].any()
