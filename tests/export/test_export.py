import contextlib
import io
import json
import math
import os
import shutil
import subprocess

import pytest
import torch

from abnet.checkpoint import save_checkpoint
from abnet.cli import main
from abnet.data import NormStats
from abnet.export import export_policy, load_exported
from abnet.export._export import SafePolicyGraph, _is_aoti_package
from abnet.models import build_policy
from abnet.tasks import get_task
from abnet.train import TrainedPolicy, load_policy

F64 = torch.float64


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A robot2d ABNet (2 heads) trained 1 epoch on 2 generated expert trajectories."""
    out = tmp_path_factory.mktemp("export") / "run"
    assert main(["train", "robot2d", "--model", "abnet", "--heads", "2", "--epochs", "1",
                 "--trajectories", "2", "--out", str(out), "--no-progress"]) == 0
    return out


@pytest.fixture(scope="module")
def trained(run_dir):
    tp = load_policy(run_dir)
    tp.policy.double()  # compare in float64
    return tp


def _robot_states(count, seed):
    """States near the obstacle (40, 15, R = 6): approaching it, inside it, and at its centre.

    At the centre L_g psi_1 = 0 and the HOCBF row reads 0 <= 2 v^2 - p1 p2 R^2: the QP is
    infeasible for small speeds. Approaching states make the constraint active.
    """
    gen = torch.Generator().manual_seed(seed)
    rand = lambda *s: torch.rand(*s, generator=gen, dtype=F64)  # noqa: E731
    k = count // 4
    c = torch.tensor([40.0, 15.0], dtype=F64)
    phi = 2 * math.pi * rand(k)
    dist = 6.0 + 4.0 * rand(k)
    pos = c + dist[:, None] * torch.stack([phi.cos(), phi.sin()], -1)
    theta = phi + math.pi + (rand(k) - 0.5)  # heading roughly towards the centre
    near = torch.cat([pos, theta[:, None], 1 + 7 * rand(k, 1)], -1)
    inside = torch.cat([c + 12 * (rand(k, 2) - 0.5), 2 * math.pi * rand(k, 1), 6 * rand(k, 1)],
                       -1)
    centre = torch.cat([c.expand(k, 2), 2 * math.pi * rand(k, 1), 2 * rand(k, 1)], -1)
    rest = count - 3 * k
    wide = torch.cat([torch.tensor([0.0, 0.0], dtype=F64) + torch.tensor([70.0, 30.0]) *
                      rand(rest, 2), 2 * math.pi * rand(rest, 1) - math.pi, 6 * rand(rest, 1)],
                     -1)
    states = torch.cat([near, inside, centre, wide])
    goals = 20 * rand(count, 1) - 10
    return states, goals


def _library_info(tp, states, goals):
    env = tp.task.make_env()
    z = tp.stats.normalize(env.observation(states, goals))
    with torch.no_grad():
        _, info = tp.policy.net(states, z, return_info=True)
    return info


def test_control_is_the_policy_on_normalised_observations(trained):
    states, goals = _robot_states(64, 1)
    env = trained.task.make_env()
    u = trained.control(states, goals)
    assert u.shape == (64, 2) and u.dtype == F64
    z = trained.stats.normalize(env.observation(states, goals))
    with torch.no_grad():
        expected = trained.policy(states, z)
    # the same net, its heads fed one shared input (control) or per-head copies (the
    # policy): products batched otherwise, which MKL may round otherwise (AMD EPYC: 4e-15)
    torch.testing.assert_close(u, expected, rtol=0, atol=1e-12)
    u2, info = trained.control(states, goals, return_info=True)
    assert torch.equal(u2, u) and info.feasible.shape == (64,)
    with pytest.raises(ValueError, match=r"state must have shape \(B, 4\)"):
        trained.control(states[:, :3], goals)
    with pytest.raises(ValueError, match="same batch size"):
        trained.control(states, goals[:3])
    with pytest.raises(TypeError, match="goal must be a floating-point tensor"):
        trained.control(states, [0.0])


@pytest.mark.parametrize("task, model, options", [
    ("robot2d", "abnet", {"learn_H": True}),
    ("robot2d", "abnet", {"input_subsets": True}),
    ("robot2d", "dfb", None),
    ("robot2d", "e2e-dr", None),
    ("robot2d", "abnet-sc", None),
    ("robot2d", "bnet-up", None),
    ("manipulator", "bnet", {"learn_H": True}),
])
def test_graph_module_is_the_library_for_each_model(task, model, options):
    t = get_task(task)
    env = t.make_env()
    torch.manual_seed(0)
    heads = None if model in ("dfb", "bnet") else 3
    policy = build_policy(model, t.hocbf(env), env.obs_dim, hidden=(16, 8), heads=heads,
                          options=options).double().eval()
    mean, std = torch.zeros(env.obs_dim, dtype=F64), torch.ones(env.obs_dim, dtype=F64)
    if task == "robot2d":
        mean, std = torch.tensor([40.0, 15, 0, 3, 0], dtype=F64), torch.tensor([15.0, 6, 2, 2, 6])
        states, goals = _robot_states(2000, 3)
    else:
        gen = torch.Generator().manual_seed(3)
        states = 4 * torch.rand(2000, 4, generator=gen, dtype=F64) - 2
        goals = 10 * torch.rand(2000, 2, generator=gen, dtype=F64) - 5
    tp = TrainedPolicy(policy, t, NormStats(mean, std.to(F64)), {})
    u_ref, info = tp.control(states, goals, return_info=True)
    u, feasible = SafePolicyGraph(tp)(states, goals)
    assert torch.equal(feasible, info.feasible)
    assert (u - u_ref).abs().max() <= 1e-9
    if task == "robot2d" and model != "e2e-dr":
        assert int((~feasible).sum()) >= 50  # the centre states


def test_float32_graph_is_the_float32_library():
    t = get_task("robot2d")
    env = t.make_env()
    torch.manual_seed(1)
    policy = build_policy("abnet", t.hocbf(env), env.obs_dim, hidden=(16, 8), heads=3).eval()
    stats = NormStats(torch.tensor([40.0, 15, 0, 3, 0], dtype=F64),
                      torch.tensor([15.0, 6, 2, 2, 6], dtype=F64))
    tp = TrainedPolicy(policy, t, stats, {})
    states, goals = _robot_states(2000, 4)
    u_ref, info = tp.control(states.float(), goals.float(), return_info=True)
    u, feasible = SafePolicyGraph(tp, torch.float32)(states.float(), goals.float())
    assert u.dtype == torch.float32 and torch.equal(feasible, info.feasible)
    assert (u - u_ref).abs().max() <= 1e-5 * (1 + u_ref.abs().max())
    assert int((~feasible).sum()) >= 50


def _compare(run, trained, states, goals):
    u, ok = run(states, goals)
    u_ref, info = trained.control(states, goals, return_info=True)
    assert u.shape == u_ref.shape and u.dtype == F64 and ok.dtype == torch.bool
    assert torch.equal(ok, info.feasible)
    return float((u - u_ref).abs().max())


def _matches_on_10000_states(run, trained, seed):
    """The exported ``run`` equals the library within 1e-6 on 10,000 states (1000+ of them
    infeasible, 1000+ with an active constraint) and at batches 1 and 3; returns the states."""
    states, goals = _robot_states(10_000, seed)
    lib = _library_info(trained, states, goals)
    assert int((~lib.qp.feasible.all(0)).sum()) >= 1000  # infeasible samples
    assert int(lib.qp.active.any(-1).any(0).sum()) >= 1000  # active constraints
    assert _compare(run, trained, states, goals) <= 1e-6
    for batch in (1, 3):
        assert _compare(run, trained, states[:batch], goals[:batch]) <= 1e-6
    return states, goals


@pytest.fixture(scope="module")
def onnx_file(trained, tmp_path_factory):
    pytest.importorskip("onnxruntime", reason="ONNX Runtime (abnet[export]) not installed")
    pytest.importorskip("onnxscript", reason="onnxscript (abnet[export]) not installed")
    path, info = export_policy(trained, tmp_path_factory.mktemp("onnx") / "p.onnx",
                               format="onnx", check=200)
    assert info.checked == 200 and info.max_error <= 1e-6 and info.flag_mismatches == 0
    return path


def test_onnx_export_matches_pytorch_on_10000_states(trained, onnx_file):
    onnx = pytest.importorskip("onnx", reason="onnx (abnet[export]) not installed")
    path = onnx_file
    graph = onnx.load(str(path)).graph
    assert [i.name for i in graph.input] == ["state", "goal"]
    assert [o.name for o in graph.output][0] == "u" and len(graph.output) == 2
    for value in (*graph.input, *graph.output):
        dim0 = value.type.tensor_type.shape.dim[0]
        assert dim0.dim_param and not dim0.HasField("dim_value")  # symbolic batch
    _matches_on_10000_states(load_exported(path), trained, seed=7)


def test_cli_export_pt2_round_trip(run_dir, trained, tmp_path, capsys):
    out = tmp_path / "policy.pt2"
    assert main(["export", "--checkpoint", str(run_dir), "--format", "pt2", "--out",
                 str(out), "--check", "100"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["format"] == "pt2" and report["model"] == "abnet"
    assert report["checked_states"] == 100 and report["max_error"] <= 1e-6
    run = load_exported(out)
    states, goals = _robot_states(10_000, 8)
    assert _compare(run, trained, states, goals) <= 1e-6
    assert _compare(run, trained, states[:1], goals[:1]) <= 1e-6


@pytest.fixture(scope="module")
def aoti_package(run_dir, tmp_path_factory):
    """``abnet export --format aoti`` of the run: AOTInductor compiles the pt2 program to
    native code (about a minute on 2 cores); returns the file and the command's report."""
    out = tmp_path_factory.mktemp("aoti") / "policy.pt2"
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        code = main(["export", "--checkpoint", str(run_dir), "--format", "aoti", "--out",
                     str(out), "--check", "100"])
    assert code == 0
    return out, json.loads(buffer.getvalue().strip().splitlines()[-1])


@pytest.mark.slow
def test_cli_export_aoti_package_matches_pytorch_on_10000_states(trained, aoti_package,
                                                                tmp_path):
    out, report = aoti_package
    assert report["format"] == "aoti" and report["checked_states"] == 100
    assert report["max_error"] <= 1e-6 and report["flag_mismatches"] == 0
    run = load_exported(out)  # compiled code by its abnet record (and its contents agree)
    states, goals = _matches_on_10000_states(run, trained, seed=9)
    # a non-finite row: the fallback (u = 0, infeasible) in the compiled code; others untouched
    bad_states = states[:4].clone()
    bad_states[1, 0], bad_states[2, 3] = float("nan"), float("inf")
    u_bad, ok_bad = run(bad_states, goals[:4])
    fine_states = bad_states.clone()
    fine_states[1:3] = states[0]
    u_fine, ok_fine = run(fine_states, goals[:4])
    assert torch.equal(u_bad[1:3], torch.zeros(2, 2, dtype=F64)) and not ok_bad[1:3].any()
    assert torch.equal(u_bad[[0, 3]], u_fine[[0, 3]]) and torch.equal(ok_bad[[0, 3]],
                                                                      ok_fine[[0, 3]])
    # finite inputs whose QP data overflow, which eager control refuses: the fallback too
    huge = torch.tensor([[40.0, 15.0, 1.0, 1e155], [1e160] * 4], dtype=F64)
    huge_goals = torch.tensor([[0.5], [1e160]], dtype=F64)
    for i in range(2):
        with pytest.raises(ValueError, match="must be finite"):
            trained.control(huge[i:i + 1], huge_goals[i:i + 1])
    u_huge, ok_huge = run(huge, huge_goals)
    assert torch.equal(u_huge, torch.zeros(2, 2, dtype=F64)) and not ok_huge.any()
    # compiled code would read other memory: dtypes and sizes are checked before the call
    with pytest.raises(ValueError, match=r"state must be a \(B, 4\) torch.float64 tensor"):
        run(states[:2].float(), goals[:2])
    with pytest.raises(ValueError, match=r"goal must be a \(B, 1\)"):
        run(states[:2], goals[:2].expand(2, 3))
    with pytest.raises(ValueError, match="same batch"):
        run(states[:2], goals[:3])
    # a plain torch.export program (also a .pt2 archive) is not taken for compiled code
    program_file = tmp_path / "program.pt2"
    export_policy(trained, program_file, format="pt2", check=0)
    assert not _is_aoti_package(program_file) and _is_aoti_package(out)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which(os.environ.get("CXX", "g++")) is None, reason="no C++ compiler")
def test_cpp_example_runs_the_aoti_package_without_python(trained, aoti_package, tmp_path):
    import runpy
    from pathlib import Path

    helper = Path(__file__).parents[2] / "examples" / "build_policy_step.py"
    binary = runpy.run_path(str(helper))["build"](tmp_path / "policy_step")
    out, _ = aoti_package
    run = load_exported(out)
    states, goals = _robot_states(8, 10)  # approaching, inside, at the centre, anywhere
    flags = set()
    for i in range(len(states)):
        args = [str(binary), str(out), *map(repr, states[i].tolist()), "--",
                *map(repr, goals[i].tolist())]
        lines = subprocess.run(args, check=True, capture_output=True, text=True).stdout
        fields = dict(line.split(" ", 1) for line in lines.strip().splitlines())
        u_cpp = torch.tensor([float(v) for v in fields["u"].split()], dtype=F64)
        u_py, ok_py = run(states[i:i + 1], goals[i:i + 1])
        assert torch.equal(u_cpp, u_py[0])  # the same compiled code, printed to 17 digits
        assert fields["feasible"] == str(int(ok_py[0]))
        assert fields["latency"].startswith("over 2000 calls: p50 ")
        flags.add(fields["feasible"])
    assert flags == {"0", "1"}  # feasible and infeasible QPs both went through C++


def test_cli_export_errors(run_dir, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["export", "--checkpoint", str(run_dir), "--format", "tflite", "--out",
              str(tmp_path / "p.x")])
    assert exc.value.code == 2
    assert "invalid choice: 'tflite'" in capsys.readouterr().err
    assert main(["export", "--checkpoint", str(tmp_path / "none"), "--format", "pt2",
                 "--out", str(tmp_path / "p.pt2")]) == 2
    assert "no checkpoint at" in capsys.readouterr().err
    from abnet.checkpoint import FORMAT

    save_checkpoint({"format": FORMAT, "model": {}, "metadata": {"task": "driving"}},
                    tmp_path / "drive")
    assert main(["export", "--checkpoint", str(tmp_path / "drive"), "--format", "onnx",
                 "--out", str(tmp_path / "d.onnx")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "driving model" in err and "not supported yet" in err
    assert not (tmp_path / "p.pt2").exists() and not (tmp_path / "d.onnx").exists()
    with pytest.raises(ValueError, match="format must be one of onnx, pt2, aoti"):
        export_policy(run_dir, tmp_path / "p.x", format="tflite")
    # AOTInductor only writes .pt2 packages: refused before any work
    assert main(["export", "--checkpoint", str(run_dir), "--format", "aoti", "--out",
                 str(tmp_path / "p.so")]) == 2
    assert "must end in .pt2" in capsys.readouterr().err


def test_stochastic_model_is_refused(tmp_path):
    t = get_task("robot2d")
    env = t.make_env()
    policy = build_policy("e2e-mcd", t.hocbf(env), env.obs_dim, hidden=(8,), heads=2)
    tp = TrainedPolicy(policy, t, NormStats(torch.zeros(5, dtype=F64),
                                            torch.ones(5, dtype=F64)), {})
    with pytest.raises(ValueError, match="random dropout"):
        export_policy(tp, tmp_path / "p.pt2", format="pt2")


def test_control_loop_example_drives_the_gym_env(onnx_file, monkeypatch, capsys):
    import runpy
    import sys
    from pathlib import Path

    example = Path(__file__).parents[2] / "examples" / "control_loop.py"
    monkeypatch.setattr(sys, "argv", [str(example), "--policy", str(onnx_file), "--steps",
                                      "20", "--rate", "1000"])
    runpy.run_path(str(example), run_name="__main__")
    out = capsys.readouterr().out
    import re

    steps = re.search(r"(\d+) steps at 1000 Hz", out)
    assert steps is not None and 1 <= int(steps.group(1)) <= 20
    p50, p90, p99 = (float(v) for v in re.search(
        r"p50 ([\d.]+) ms \| p90 ([\d.]+) ms \| p99 ([\d.]+) ms", out).groups())
    assert 0 < p50 <= p90 <= p99


def test_export_refuses_a_file_that_differs_from_pytorch(tmp_path, monkeypatch):
    import abnet.export._export as export

    t = get_task("robot2d")
    env = t.make_env()
    policy = build_policy("e2e", t.hocbf(env), env.obs_dim, hidden=(8,))
    tp = TrainedPolicy(policy.eval(), t, NormStats(torch.zeros(5, dtype=F64),
                                                   torch.ones(5, dtype=F64)), {})
    path, info = export_policy(tp, tmp_path / "ok.pt2", format="pt2", check=50)
    assert info.checked == 50 and info.max_error == 0.0 and info.model == "e2e"
    run = export._run_file

    def off(*args):
        u, ok = run(*args)
        return u + 1e-5, ok

    monkeypatch.setattr(export, "_run_file", off)
    with pytest.raises(ValueError, match=r"differs from PyTorch at 50 check states"):
        export_policy(tp, tmp_path / "bad.pt2", format="pt2", check=50)


def test_softplus_of_the_onnx_graph_is_torchs():
    from abnet.export._export import _softplus

    x = torch.linspace(-700, 40, 100_001, dtype=F64)
    ref = torch.nn.functional.softplus(x)
    assert ((_softplus(x) - ref).abs() / ref).max() <= 1e-11
    assert torch.equal(_softplus(x[x > 20]), x[x > 20])
