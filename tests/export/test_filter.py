"""abnet.export.export_filter: a SafetyFilter as one graph, checked against the eager filter."""

import json
import os
import shutil
import subprocess
import textwrap
import zipfile

import pytest
import torch

from abnet.cbf import HOCBF, SafetyFilter
from abnet.cli import main
from abnet.envs import Manipulator, Robot2D
from abnet.export import SafetyFilterGraph, export_filter, load_exported
from abnet.export._filter import _check_inputs

F64 = torch.float64
NAN, INF = float("nan"), float("inf")
# only braking (u2 <= -0.5): the fallback "zero" clipped to the bounds is (0, -0.5)
BRAKING = {"u_min": (-2.0, -5.0), "u_max": (2.0, -0.5)}

# A user's filter in a file of its own (`abnet export --filter FILE.py:NAME`): a single
# integrator in the plane kept out of the unit disc; one HOCBF row, no bounds.
USER_FILE = textwrap.dedent('''
    import torch
    from abnet.cbf import HOCBF, ControlAffineSystem, SafetyConstraint, SafetyFilter

    def f(x):
        return torch.zeros_like(x)

    def g(x):
        return torch.eye(2, dtype=x.dtype).expand(*x.shape[:-1], 2, 2)

    system = ControlAffineSystem(f, g, state_dim=2, control_dim=2)
    DISC = SafetyFilter(HOCBF(system, SafetyConstraint(lambda x: (x * x).sum(-1) - 1.0)),
                        penalties=2.0)
    NOT_A_FILTER = 3
''')


def _braking_filter(**options):
    env = Robot2D()
    hocbf = HOCBF(env.system, env.constraints, **BRAKING)
    return SafetyFilter(hocbf, penalties=(1.0, 2.0), H=(1.0, 4.0), **options)


@pytest.fixture(scope="module")
def braking_file(tmp_path_factory):
    """A pt2 file of the braking robot2d filter (H, per-order penalties), checked at 1,000
    states around the obstacle (about 20 s on 2 shared cores)."""
    filt = _braking_filter()
    path, info = export_filter(filt, tmp_path_factory.mktemp("filter") / "braking.pt2",
                               format="pt2", env=Robot2D())
    return filt, path, info, load_exported(path)  # (loaded once: a few seconds)


def _centre_states(count, seed):
    """At the obstacle's centre, slow: no control within the bounds meets the HOCBF row."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.cat([torch.tensor([[40.0, 15.0]], dtype=F64).expand(count, 2),
                   6.28 * torch.rand(count, 1, generator=gen, dtype=F64),
                   torch.rand(count, 1, generator=gen, dtype=F64)], -1)
    return x, 4 * torch.rand(count, 2, generator=gen, dtype=F64) - 2


def test_the_file_is_the_eager_filter_at_1000_states(braking_file):
    filt, _, info, run = braking_file
    assert (info.format, info.model, info.dtype) == ("pt2", "safety-filter", "float64")
    assert info.checked == 1000 and info.max_error <= 1e-9 and info.flag_mismatches == 0
    # other states of the same region: the file, loaded by its record, against eager
    x, u_nom = _check_inputs(filt, 1000, 11, None, None, Robot2D())
    u_file, ok_file = run(x, u_nom)
    u_ref, ref = filt(x, u_nom)
    assert (u_file - u_ref).abs().max() <= 1e-9 and torch.equal(ok_file, ref.feasible)
    # the region holds every case: untouched, filtered, relaxed
    assert int((~ref.intervened).sum()) >= 50 and int((ref.intervened & ref.feasible).sum()) >= 50
    assert int(ref.relaxed.sum()) >= 50
    # one state alone (batch 1) gives the same
    u_one, ok_one = run(x[:1], u_nom[:1])
    assert (u_one - u_ref[:1]).abs().max() <= 1e-9 and bool(ok_one[0]) == bool(ref.feasible[0])


def test_the_record_names_a_filter_and_its_inputs(braking_file):
    _, path, _, _ = braking_file
    with zipfile.ZipFile(path) as archive:
        name, = (n for n in archive.namelist() if n.endswith("/extra/abnet.json"))
        record = json.loads(archive.read(name))
    assert record["kind"] == "filter" and record["inputs"] == ["x", "u_nom"]
    assert (record["state_dim"], record["control_dim"], record["model"]) == (4, 2,
                                                                             "safety-filter")
    assert "goal_dim" not in record


def test_non_finite_rows_get_the_clipped_zero_and_are_infeasible_in_the_file(braking_file):
    filt, _, _, run = braking_file
    x, u_nom = _check_inputs(filt, 12, 4, None, None, Robot2D())
    bad = torch.zeros(12, dtype=torch.bool)
    for row, (j, value) in enumerate([(0, NAN), (3, INF), (2, -INF)]):
        x[3 * row + 1, j] = value  # rows 1, 4, 7: the state
        bad[3 * row + 1] = True
    u_nom[9, 0], u_nom[10, 1] = NAN, -INF  # rows 9, 10: the nominal control
    bad[9] = bad[10] = True
    u, ok = run(x, u_nom)
    assert torch.equal(u[bad], torch.tensor([[0.0, -0.5]], dtype=F64).expand(5, 2))
    assert not bool(ok[bad].any())
    # the eager filter does the same, and the other rows are its own
    u_ref, ref = filt(x, u_nom)
    assert torch.equal(u_ref[bad], u[bad]) and torch.equal(ref.feasible, ok)
    assert (u[~bad] - u_ref[~bad]).abs().max() <= 1e-9 and bool(ok[~bad].any())


def test_infeasible_states_get_the_eager_least_violation_control(braking_file):
    filt, _, _, run = braking_file
    x, u_nom = _centre_states(50, 2)
    u, ok = run(x, u_nom)
    u_ref, ref = filt(x, u_nom)
    assert bool(ref.relaxed.all()) and not bool(ok.any())
    assert (u - u_ref).abs().max() <= 1e-9
    # the HOCBF row gives way, the bounds do not
    lo, hi = torch.tensor(BRAKING["u_min"], dtype=F64), torch.tensor(BRAKING["u_max"], dtype=F64)
    assert bool(((u >= lo - 1e-12) & (u <= hi + 1e-12)).all())


def test_fallback_on_infeasible_in_the_graph():
    filt = _braking_filter(on_infeasible="fallback")
    x, u_nom = _centre_states(20, 3)
    x = torch.cat([x, torch.tensor([[30.0, 15.0, 0.0, 2.0]], dtype=F64)])  # one feasible
    u_nom = torch.cat([u_nom, torch.tensor([[0.0, -1.0]], dtype=F64)])
    u, ok = SafetyFilterGraph(filt)(x, u_nom)
    u_ref, ref = filt(x, u_nom)
    assert ok.tolist() == ref.feasible.tolist() == [False] * 20 + [True]
    assert torch.equal(u[:20], torch.tensor([[0.0, -0.5]], dtype=F64).expand(20, 2))
    assert (u - u_ref).abs().max() <= 1e-12


def _two_obstacles():
    return Robot2D(obstacles=((40.0, 15.0, 6.0), (52.0, 8.0, 3.0)))


def test_two_obstacles_relaxed_as_the_optimum():
    """At a state on the first obstacle's centre the graph's least-violation control is the
    optimum, the nominal control clipped to the bounds (the first row is zero there, the
    second inactive), as the eager filter's is (an interior point on the slack problem was
    off by 5 in an objective of 5.8e9)."""
    filt = SafetyFilter.from_env(_two_obstacles())
    x = torch.tensor([[40.0, 15.0, -2.49836182523404, 0.6144716440333091]], dtype=F64)
    u_nom = torch.tensor([[0.9577792370908886, 6.277743604455418]], dtype=F64)
    u, ok = SafetyFilterGraph(filt)(x, u_nom)
    torch.testing.assert_close(u, torch.tensor([[0.9577792370908886, 5.0]], dtype=F64))
    u_ref, ref = filt(x, u_nom)
    assert not bool(ok[0]) and bool(ref.relaxed[0])
    torch.testing.assert_close(u_ref, u, rtol=0, atol=1e-9)


@pytest.mark.parametrize(("make_env", "options"), [
    (Robot2D, {}),
    (Robot2D, {"use_bounds": False}),  # one row: the closed form
    (_two_obstacles, {}),
    (_two_obstacles, {"use_bounds": False}),  # least violation of every row (no bounds)
    (Manipulator, {"penalties": (2.0, 1.0)}),
    (Robot2D, {"H": [[2.0, 0.5], [0.5, 1.0]]}),
    (Manipulator, {"margin": 0.5}),  # the HOCBF rows with room to spare
], ids=["robot2d", "one-row", "two-obstacles", "two-obstacles-unbounded", "manipulator",
        "full-H", "margin"])
def test_the_graph_is_the_eager_filter(make_env, options):
    env = make_env()
    filt = SafetyFilter.from_env(env, **options)
    x, u_nom = _check_inputs(filt, 1000, 5, None, None, env)
    u, ok = SafetyFilterGraph(filt)(x, u_nom)
    u_ref, ref = filt(x, u_nom)
    assert torch.equal(ok, ref.feasible)
    assert bool(ref.intervened.any()) and not bool(ref.intervened.all())
    assert float((u - u_ref).abs().max()) <= 1e-9


def test_the_float32_graph_is_the_float32_filter():
    filt = SafetyFilter.from_env(Robot2D())
    x, u_nom = _check_inputs(filt, 500, 6, None, None, Robot2D())
    x, u_nom = x.float(), u_nom.float()
    u, ok = SafetyFilterGraph(filt, torch.float32)(x, u_nom)
    u_ref, ref = filt(x, u_nom)
    assert u.dtype == torch.float32
    assert (u - u_ref).abs().max() <= 1e-3
    assert int((ok != ref.feasible).sum()) <= 2  # float32 rows at the feasibility boundary


@pytest.mark.parametrize(("options", "fragment"), [
    ({"on_infeasible": "raise"}, "on_infeasible='raise' cannot be exported: an exported graph "
                                 "cannot raise"),
    ({"fallback": "hold"}, "fallback='hold' cannot be exported: it applies the control of the "
                           "previous call"),
    ({"fallback": lambda x, u: u}, "a callable fallback cannot be exported: its Python code"),
], ids=["raise", "hold", "callable"])
def test_configurations_a_graph_cannot_hold_are_refused(options, fragment, tmp_path):
    filt = SafetyFilter.from_env(Robot2D(), **options)
    with pytest.raises(ValueError, match=fragment):
        SafetyFilterGraph(filt)
    with pytest.raises(ValueError, match=fragment):
        export_filter(filt, tmp_path / "f.pt2", format="pt2")
    assert list(tmp_path.iterdir()) == []  # refused before any work: no file, no lock


def _user_file(folder):
    path = folder / "my_filter.py"
    path.write_text(USER_FILE)
    return path


def test_a_users_filter_is_checked_at_the_given_states(tmp_path):
    import runpy

    filt = runpy.run_path(str(_user_file(tmp_path)))["DISC"]
    gen = torch.Generator().manual_seed(0)
    x = 3 * torch.rand(37, 2, generator=gen, dtype=F64) - 1.5  # around the disc
    path, info = export_filter(filt, tmp_path / "disc.pt2", format="pt2", states=x)
    assert info.checked == 37 and info.max_error <= 1e-12 and info.flag_mismatches == 0
    u_nom = torch.randn(37, 2, generator=gen, dtype=F64)
    u, ok = load_exported(path)(x, u_nom)
    u_ref, ref = filt(x, u_nom)
    assert (u - u_ref).abs().max() <= 1e-12 and torch.equal(ok, ref.feasible)
    assert bool(ref.intervened.any())


@pytest.mark.parametrize("name", ["robot2d", "manipulator"])
def test_cli_filter_of_an_env_is_its_default_filter(name):
    from abnet.cli import _load_filter

    filt, env = _load_filter(name)
    assert type(env) is {"robot2d": Robot2D, "manipulator": Manipulator}[name]
    lo, hi = env.control_bounds
    assert [t.tolist() for t in filt.hocbf.control_limits()] == [lo.tolist(), hi.tolist()]
    assert (filt.on_infeasible, filt.fallback, filt.penalties.tolist()) == (
        "relax", "zero", [[1.0, 1.0]])


def test_cli_exports_the_robot2d_filter(tmp_path, capsys):
    out = tmp_path / "robot2d-filter.pt2"
    assert main(["export", "--filter", "robot2d", "--format", "pt2", "--out", str(out),
                 "--check", "300"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["model"] == "safety-filter" and report["checked_states"] == 300
    assert report["max_error"] <= 1e-9 and report["flag_mismatches"] == 0
    filt = SafetyFilter.from_env(Robot2D())
    x, u_nom = _centre_states(5, 1)
    u, ok = load_exported(out)(x, u_nom)
    u_ref, ref = filt(x, u_nom)
    assert (u - u_ref).abs().max() <= 1e-9 and torch.equal(ok, ref.feasible)


def test_cli_exports_a_filter_of_a_users_file(tmp_path, capsys):
    path = _user_file(tmp_path)
    out = tmp_path / "disc.pt2"
    assert main(["export", "--filter", f"{path}:DISC", "--format", "pt2", "--out", str(out),
                 "--check", "200"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["checked_states"] == 200 and report["max_error"] <= 1e-12
    u, ok = load_exported(out)(torch.tensor([[0.0, 2.0]], dtype=F64),
                               torch.tensor([[0.0, -10.0]], dtype=F64))
    # b = 3, ḃ = 4 u_y >= -2 b: u_y = -1.5, the projection of the nominal control
    torch.testing.assert_close(u, torch.tensor([[0.0, -1.5]], dtype=F64))
    assert bool(ok[0])


@pytest.mark.parametrize(("spec", "fragment"), [
    ("{file}:MISSING", r"my_filter.py defines no 'MISSING' \(its SafetyFilter objects: DISC\)"),
    ("{file}:NOT_A_FILTER", "NOT_A_FILTER in .*my_filter.py is a int, not an "
                            "abnet.cbf.SafetyFilter"),
    ("{folder}/none.py:DISC", "no file .*none.py"),
    ("robot3d", "give robot2d or manipulator, or FILE.py:NAME"),
    ("{file}:", "give robot2d or manipulator, or FILE.py:NAME"),
], ids=["missing-name", "not-a-filter", "no-file", "unknown-env", "no-name"])
def test_cli_filter_spec_errors(tmp_path, capsys, spec, fragment):
    import re

    path = _user_file(tmp_path)
    spec = spec.format(file=path, folder=tmp_path)
    out = tmp_path / "f.pt2"
    assert main(["export", "--filter", spec, "--format", "pt2", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --filter ") and err.count("\n") == 1
    assert re.search(fragment, err), err
    assert not out.exists()


def test_cli_filter_and_checkpoint_are_exclusive_and_the_file_is_no_output(tmp_path, capsys):
    path = _user_file(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main(["export", "--filter", "robot2d", "--checkpoint", str(tmp_path), "--format",
              "pt2", "--out", str(tmp_path / "f.pt2")])
    assert exc.value.code == 2
    assert "not allowed with argument" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["export", "--format", "pt2", "--out", str(tmp_path / "f.pt2")])
    assert "one of the arguments --checkpoint --filter is required" in capsys.readouterr().err
    before = path.read_text()
    assert main(["export", "--filter", f"{path}:DISC", "--format", "pt2", "--out",
                 str(path)]) == 2
    assert "is the input" in capsys.readouterr().err and path.read_text() == before
    with pytest.raises(SystemExit):
        main(["export", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "this imports FILE.py and so runs its code (only name a file you trust)" in help_text


@pytest.mark.slow  # ONNX export of the graph: about 40 s on 2 shared cores
def test_onnx_file_is_the_eager_filter_at_1000_states(tmp_path):
    pytest.importorskip("onnxruntime", reason="ONNX Runtime (abnet[export]) not installed")
    pytest.importorskip("onnxscript", reason="onnxscript (abnet[export]) not installed")
    filt = _braking_filter()
    path, info = export_filter(filt, tmp_path / "braking.onnx", env=Robot2D())
    assert info.format == "onnx" and info.checked == 1000
    assert info.max_error <= 1e-9 and info.flag_mismatches == 0
    x, u_nom = _check_inputs(filt, 1000, 12, None, None, Robot2D())
    x[3, 0], u_nom[5, 1] = NAN, INF
    u, ok = load_exported(path)(x, u_nom)
    u_ref, ref = filt(x, u_nom)
    assert (u - u_ref).abs().max() <= 1e-9 and torch.equal(ok, ref.feasible)
    assert u[3].tolist() == u[5].tolist() == [0.0, -0.5] and not bool(ok[3] | ok[5])


@pytest.mark.slow  # AOTInductor compiles the filter (minutes), then the C++ example is built
@pytest.mark.skipif(shutil.which(os.environ.get("CXX", "g++")) is None, reason="no C++ compiler")
def test_cpp_example_runs_an_aoti_filter_package(tmp_path, capsys):
    import runpy
    from pathlib import Path

    out = tmp_path / "filter-aoti.pt2"
    assert main(["export", "--filter", "robot2d", "--format", "aoti", "--out", str(out),
                 "--check", "200"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["format"] == "aoti" and report["max_error"] <= 1e-9
    helper = Path(__file__).parents[2] / "examples" / "build_policy_step.py"
    binary = runpy.run_path(str(helper))["build"](tmp_path / "policy_step")
    run = load_exported(out)
    filt = SafetyFilter.from_env(Robot2D())
    x, u_nom = _check_inputs(filt, 8, 13, None, None, Robot2D())
    x[7], u_nom[7] = torch.tensor([40.0, 15.0, 0.0, 0.5]), torch.tensor([0.0, 1.0])  # relaxed
    flags = set()
    for i in range(len(x)):
        args = [str(binary), str(out), *map(repr, x[i].tolist()), "--",
                *map(repr, u_nom[i].tolist())]
        lines = subprocess.run(args, check=True, capture_output=True, text=True).stdout
        fields = dict(line.split(" ", 1) for line in lines.strip().splitlines())
        u_cpp = torch.tensor([float(v) for v in fields["u"].split()], dtype=F64)
        u_py, ok_py = run(x[i:i + 1], u_nom[i:i + 1])
        assert torch.equal(u_cpp, u_py[0])  # the same compiled code, printed to 17 digits
        assert fields["feasible"] == str(int(ok_py[0]))
        flags.add(fields["feasible"])
    assert flags == {"0", "1"}
    wrong = subprocess.run([str(binary), str(out), "1", "2", "3", "4", "--", "0"],
                           capture_output=True, text=True)
    assert wrong.returncode == 2
    assert "this filter takes 4 state and 2 nominal control numbers" in wrong.stderr


@pytest.mark.parametrize("size", [1e155, 1e200])
def test_the_graph_refuses_what_it_cannot_solve_within_the_bounds(size):
    # the graph has no rescaling: a huge nominal control would come back as itself
    env = Robot2D()
    filt = SafetyFilter.from_env(env)
    u, ok = SafetyFilterGraph(filt)(env.initial_state(2),
                                    torch.tensor([[size, 0.0], [0.5, 0.5]], dtype=F64))
    assert ok.tolist() == [False, True]
    assert u[0].tolist() == [0.0, 0.0] and u[1].tolist() == [0.5, 0.5]
