"""Bad input of abnet.export: non-finite states, failed or interrupted writes, the output lock,
files without (or with a false) abnet record, an output over the input checkpoint."""

import errno
import fcntl
import os
import zipfile

import pytest
import torch

from abnet.cli import main
from abnet.data import NormStats
from abnet.export import SafePolicyGraph, export_policy, load_exported
from abnet.models import build_policy
from abnet.tasks import get_task
from abnet.train import TrainedPolicy

F64 = torch.float64
NAN, INF = float("nan"), float("inf")


def _policy(model="abnet"):
    t = get_task("robot2d")
    env = t.make_env()
    torch.manual_seed(0)
    heads = 2 if model == "abnet" else None
    policy = build_policy(model, t.hocbf(env), env.obs_dim, hidden=(8,), heads=heads)
    stats = NormStats(torch.tensor([40.0, 15, 0, 3, 0], dtype=F64),
                      torch.tensor([15.0, 6, 2, 2, 6], dtype=F64))
    return TrainedPolicy(policy.double().eval(), t, stats, {})


@pytest.fixture(scope="module")
def abnet_policy():
    return _policy()


@pytest.fixture(scope="module")
def small():
    """An e2e policy (no QP): the quickest file to write."""
    return _policy("e2e")


def _states():
    """12 rows: good ones (near and inside the obstacle) mixed with NaN / ±inf rows."""
    gen = torch.Generator().manual_seed(5)
    s = torch.cat([torch.tensor([[40.0, 15.0]]) + 12 * (torch.rand(12, 2, generator=gen) - .5),
                   torch.rand(12, 1, generator=gen) * 6, 6 * torch.rand(12, 1, generator=gen)],
                  -1).to(F64)
    g = (20 * torch.rand(12, 1, generator=gen) - 10).to(F64)
    bad = torch.zeros(12, dtype=torch.bool)
    for row, (j, value) in enumerate([(0, NAN), (3, INF), (2, -INF)]):
        s[3 * row + 1, j] = value  # rows 1, 4, 7: a bad state component
        bad[3 * row + 1] = True
    g[9, 0], g[10, 0] = NAN, INF  # rows 9, 10: a bad goal
    s[10, 1] = NAN
    bad[9] = bad[10] = True
    return s, g, bad


@pytest.fixture(scope="module", params=["pt2", "onnx"])
def exported(request, abnet_policy, tmp_path_factory):
    if request.param == "onnx":
        pytest.importorskip("onnxruntime", reason="ONNX Runtime (abnet[export]) not installed")
        pytest.importorskip("onnxscript", reason="onnxscript (abnet[export]) not installed")
    path, _ = export_policy(abnet_policy, tmp_path_factory.mktemp("nf") / f"p.{request.param}",
                            format=request.param, check=20)
    return request.param, path


def test_non_finite_rows_are_infeasible_with_zero_control(exported, abnet_policy):
    fmt, path = exported
    s, g, bad = _states()
    run = load_exported(path)
    u, ok = run(s, g)
    assert torch.equal(ok[bad], torch.zeros(int(bad.sum()), dtype=torch.bool))
    assert torch.equal(u[bad], torch.zeros(int(bad.sum()), 2, dtype=F64))  # the fallback
    # the good rows: bit for bit what the file gives them when the bad rows are replaced by
    # finite ones (same batch size: the same kernels), and the library's control
    s_fine, g_fine = s.clone(), g.clone()
    s_fine[bad], g_fine[bad] = s[0], g[0]
    u_fine, ok_fine = run(s_fine, g_fine)
    assert torch.equal(u[~bad], u_fine[~bad]) and torch.equal(ok[~bad], ok_fine[~bad])
    u_good, ok_good = run(s[~bad].contiguous(), g[~bad].contiguous())  # alone: within rounding
    assert (u[~bad] - u_good).abs().max() <= 1e-12 and torch.equal(ok[~bad], ok_good)
    u_ref, info = abnet_policy.control(s[~bad], g[~bad], return_info=True)
    assert (u_good - u_ref).abs().max() <= 1e-9 and torch.equal(ok_good, info.feasible)
    assert bool(ok_good.any())
    # the eager graph module agrees with the file
    u_eager, ok_eager = SafePolicyGraph(abnet_policy)(s, g)
    assert torch.equal(ok_eager, ok) and (u_eager - u).abs().max() <= 1e-9
    # the eager control refuses such input (it is the graph that maps it to the fallback)
    with pytest.raises(ValueError):
        abnet_policy.control(s, g)


def _leftovers(folder, keep):
    return sorted(p.name for p in folder.iterdir() if p.name not in keep)


def test_failed_check_leaves_the_old_file(small, tmp_path, monkeypatch):
    import abnet.export._export as export

    out = tmp_path / "p.pt2"
    export_policy(small, out, format="pt2", check=10)
    before = out.read_bytes()
    run = export._run_file
    monkeypatch.setattr(export, "_run_file", lambda *a: (run(*a)[0] + 1e-3, run(*a)[1]))
    with pytest.raises(ValueError, match="differs from PyTorch.*was not written"):
        export_policy(small, out, format="pt2", check=10, seed=1)
    assert out.read_bytes() == before
    assert _leftovers(tmp_path, {"p.pt2", ".p.pt2.lock"}) == []  # no temporary file left


@pytest.mark.parametrize("fault", [KeyboardInterrupt, OSError(errno.ENOSPC, "No space left "
                                                                            "on device")])
def test_interrupted_or_full_disk_write_leaves_the_old_file(small, tmp_path, monkeypatch, fault):
    out = tmp_path / "p.pt2"
    export_policy(small, out, format="pt2", check=0)
    before = out.read_bytes()

    def broken_save(program, f, **kwargs):
        with open(f, "wb") as handle:
            handle.write(b"PK\x03\x04 half a file")
        raise fault

    monkeypatch.setattr(torch.export, "save", broken_save)
    if fault is KeyboardInterrupt:
        with pytest.raises(KeyboardInterrupt):
            export_policy(small, out, format="pt2", check=0)
    else:
        with pytest.raises(ValueError, match=r"could not write .*p.pt2: No space left on device "
                                             r"\(disk full\); the file there.*unchanged") as err:
            export_policy(small, out, format="pt2", check=0)
        assert "\n" not in str(err.value)
    assert out.read_bytes() == before
    assert _leftovers(tmp_path, {"p.pt2", ".p.pt2.lock"}) == []


def test_a_second_export_to_the_same_file_is_refused(small, tmp_path):
    out = tmp_path / "p.pt2"
    out.write_bytes(b"old")
    fd = os.open(tmp_path / ".p.pt2.lock", os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # another export holds it
        with pytest.raises(ValueError, match="being written by another export"):
            export_policy(small, out, format="pt2", check=0)
    finally:
        os.close(fd)
    assert out.read_bytes() == b"old"
    export_policy(small, out, format="pt2", check=0)  # released: written
    assert load_exported(out) is not None
    assert (os.stat(tmp_path / ".p.pt2.lock").st_mode & 0o777) == 0o600


def test_a_lock_file_that_is_a_symlink_is_refused(small, tmp_path):
    victim = tmp_path / "victim"
    victim.write_bytes(b"keep")
    (tmp_path / ".p.pt2.lock").symlink_to(victim)
    with pytest.raises(ValueError, match="lock file .* symbolic link"):
        export_policy(small, tmp_path / "p.pt2", format="pt2", check=0)
    assert victim.read_bytes() == b"keep" and not (tmp_path / "p.pt2").exists()


def test_format_comes_from_the_record_not_the_name(small, tmp_path):
    import json

    out = tmp_path / "p.pt2"
    export_policy(small, out, format="pt2", check=0)
    with zipfile.ZipFile(out) as archive:
        name, = (n for n in archive.namelist() if n.endswith("/extra/abnet.json"))
        record = json.loads(archive.read(name))
    assert record["format"] == "pt2" and record["dtype"] == "float64"
    assert (record["state_dim"], record["goal_dim"], record["control_dim"]) == (4, 1, 2)
    from abnet import __version__

    assert record["abnet_version"] == __version__
    # a program saved without the record: refused unless the format is given
    plain = tmp_path / "plain.pt2"
    graph = SafePolicyGraph(small)
    program = torch.export.export(graph, (torch.zeros(2, 4, dtype=F64),
                                          torch.zeros(2, 1, dtype=F64)))
    torch.export.save(program, str(plain))
    with pytest.raises(ValueError, match="has no abnet export record.*pass format="):
        load_exported(plain)
    assert load_exported(plain, format="pt2") is not None
    # an archive holding an aotinductor/ entry is not loaded as native code by its entry name
    fake = tmp_path / "fake.pt2"
    fake.write_bytes(plain.read_bytes())
    with zipfile.ZipFile(fake, "a") as archive:
        archive.writestr("plain/data/aotinductor/model/model.so", b"\x7fELF not code")
    with pytest.raises(ValueError, match="has no abnet export record"):
        load_exported(fake)
    # nor when its record says pt2 (the record disagrees with the content)
    lying = tmp_path / "lying.pt2"
    lying.write_bytes(out.read_bytes())
    with zipfile.ZipFile(lying, "a") as archive:
        archive.writestr("p/data/aotinductor/model/model.so", b"\x7fELF not code")
    with pytest.raises(ValueError, match="record says format 'pt2' but the file is an "
                                         "AOTInductor package"):
        load_exported(lying)
    # a record that says aoti on a plain program: refused too
    claims = tmp_path / "claims.pt2"
    torch.export.save(program, str(claims), extra_files={"abnet.json": json.dumps(
        {**record, "format": "aoti"})})
    with pytest.raises(ValueError, match="record says format 'aoti' but the file is a "
                                         "torch.export archive"):
        load_exported(claims)


def test_onnx_record_and_a_file_without_it(small, tmp_path):
    onnx = pytest.importorskip("onnx", reason="onnx (abnet[export]) not installed")
    pytest.importorskip("onnxruntime", reason="ONNX Runtime (abnet[export]) not installed")
    pytest.importorskip("onnxscript", reason="onnxscript (abnet[export]) not installed")
    import json

    out = tmp_path / "p.onnx"
    export_policy(small, out, format="onnx", check=10)
    model = onnx.load(str(out))
    props = {p.key: p.value for p in model.metadata_props}
    assert json.loads(props["abnet"])["format"] == "onnx"
    renamed = tmp_path / "p.pt2"  # the name does not decide: the record does
    renamed.write_bytes(out.read_bytes())
    s, g = torch.zeros(3, 4, dtype=F64), torch.zeros(3, 1, dtype=F64)
    assert torch.equal(load_exported(renamed)(s, g)[0], load_exported(out)(s, g)[0])
    del model.metadata_props[:]
    bare = tmp_path / "bare.onnx"
    onnx.save(model, str(bare))
    with pytest.raises(ValueError, match="has no abnet export record"):
        load_exported(bare)
    assert load_exported(bare, format="onnx")(s, g)[0].shape == (3, 2)
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="has no abnet export record"):
        load_exported(junk)


def test_cli_export_over_the_input_checkpoint_is_refused(tmp_path, capsys):
    folder = tmp_path / "run"
    folder.mkdir()
    checkpoint = folder / "checkpoint.pt"
    checkpoint.write_bytes(b"weights")
    for source, out in ((checkpoint, checkpoint), (folder, checkpoint),
                        (folder, folder / "." / "checkpoint.pt")):
        code = main(["export", "--checkpoint", str(source), "--format", "pt2", "--out",
                     str(out), "--check", "0"])
        err = capsys.readouterr().err
        assert code == 2 and err.startswith("error: ") and err.count("\n") == 1
        assert "is the input" in err and "checkpoint.pt" in err
    assert checkpoint.read_bytes() == b"weights"
    link = tmp_path / "link.pt"
    link.symlink_to(checkpoint)
    assert main(["export", "--checkpoint", str(link), "--format", "pt2", "--out",
                 str(checkpoint), "--check", "0"]) == 2
    assert "is the input" in capsys.readouterr().err
    assert checkpoint.read_bytes() == b"weights"


# ------------------------------------------- overflow inside, the loaded file's input checks

def test_a_finite_state_that_overflows_inside_is_infeasible_with_zero_control(exported,
                                                                               abnet_policy):
    """A state of 1e300 is finite but its control is not: u = 0, feasible False (it was NaN
    flagged feasible); the finite rows beside it keep the eager control."""
    _, path = exported
    run = load_exported(path)
    s = torch.tensor([[1e300, 15.0, 1.0, 1.0], [35.0, 12.0, 1.0, 2.0]], dtype=F64)
    g = torch.tensor([[0.0], [2.0]], dtype=F64)
    u, feasible = run(s, g)
    assert u[0].tolist() == [0.0, 0.0] and not bool(feasible[0])
    u_ref, info = abnet_policy.control(s[1:], g[1:], return_info=True)
    torch.testing.assert_close(u[1:], u_ref, rtol=1e-9, atol=1e-9)
    assert bool(feasible[1]) == bool(info.feasible[0])


@pytest.mark.parametrize(("state", "goal", "error", "fragment"), [
    (torch.zeros(2, 3, dtype=F64), torch.zeros(2, 1, dtype=F64), ValueError,
     r"state must be a \(B, 4\) torch.float64 tensor for p\.\w+, got \(2, 3\)"),
    (torch.zeros(2, 4), torch.zeros(2, 1), ValueError, r"got \(2, 4\) torch.float32"),
    (torch.zeros(2, 4, dtype=F64), torch.zeros(3, 1, dtype=F64), ValueError,
     "state and goal must have the same batch, got 2 and 3"),
    ([[0.0] * 4], torch.zeros(1, 1, dtype=F64), TypeError, "state must be a torch.Tensor"),
], ids=["state-size", "float32", "batch", "list"])
def test_the_loaded_file_checks_its_inputs(exported, state, goal, error, fragment):
    """Shapes, dtype and type are refused by abnet in one message (they were torch guard
    failures, ONNX Runtime errors or an AttributeError)."""
    with pytest.raises(error, match=fragment):
        load_exported(exported[1])(state, goal)


def test_an_empty_batch_gives_empty_outputs(exported):
    u, feasible = load_exported(exported[1])(torch.zeros(0, 4, dtype=F64),
                                             torch.zeros(0, 1, dtype=F64))
    assert tuple(u.shape) == (0, 2) and u.dtype == F64
    assert tuple(feasible.shape) == (0,) and feasible.dtype == torch.bool


def _rewrite_record(src, dst, **changes):
    import json

    with zipfile.ZipFile(src) as archive:
        items = {name: archive.read(name) for name in archive.namelist()}
    name = next(n for n in items if n.endswith("/extra/abnet.json"))
    items[name] = json.dumps({**json.loads(items[name]), **changes}).encode()
    with zipfile.ZipFile(dst, "w") as archive:
        for item, data in items.items():
            archive.writestr(item, data)


@pytest.mark.parametrize("change", [{"state_dim": 9}, {"dtype": "float32"}],
                         ids=["state_dim", "dtype"])
def test_a_record_that_disagrees_with_the_program_is_refused(small, tmp_path, change):
    """The record and the program's inputs must agree (the program ran regardless)."""
    path, _ = export_policy(small, tmp_path / "p.pt2", format="pt2", check=0)
    _rewrite_record(path, tmp_path / "q.pt2", **change)
    with pytest.raises(ValueError, match=r"its abnet record \(dtype, state_dim, goal_dim\)"):
        load_exported(tmp_path / "q.pt2")


def test_files_that_are_not_of_the_named_format_are_refused(small, tmp_path):
    path, _ = export_policy(small, tmp_path / "p.pt2", format="pt2", check=0)
    noise = tmp_path / "noise.onnx"
    noise.write_bytes(os.urandom(300))
    if _has_ort():
        for source in (noise, path):  # ONNX Runtime's InvalidProtobuf
            with pytest.raises(ValueError, match="is not a readable ONNX model"):
                load_exported(source, format="onnx")
    with pytest.raises(ValueError, match="is not a loadable AOTInductor package"):
        load_exported(path, format="aoti")  # a program without compiled code
    with pytest.raises(ValueError, match="is not a readable torch.export program"):
        load_exported(noise, format="pt2")


def _has_ort():
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def test_a_source_that_is_neither_a_path_nor_a_policy(tmp_path):
    with pytest.raises(TypeError, match="source must be a checkpoint path or an "
                       "abnet.train.TrainedPolicy, got int"):
        export_policy(12, tmp_path / "p.pt2", format="pt2")


# ------------------------------------------------------------------ safety-filter files

def _disc_filter(**options):
    """A single integrator in the plane kept out of the unit disc (one row, no bounds)."""
    from abnet.cbf import HOCBF, ControlAffineSystem, SafetyConstraint, SafetyFilter

    system = ControlAffineSystem(
        lambda x: torch.zeros_like(x),
        lambda x: torch.eye(2, dtype=x.dtype).expand(*x.shape[:-1], 2, 2),
        state_dim=2, control_dim=2)
    return SafetyFilter(HOCBF(system, SafetyConstraint(lambda x: (x * x).sum(-1) - 1.0)),
                        penalties=2.0, **options)


@pytest.fixture(scope="module", params=["pt2", "onnx"])
def filter_file(request, tmp_path_factory):
    if request.param == "onnx":
        pytest.importorskip("onnxruntime", reason="ONNX Runtime (abnet[export]) not installed")
        pytest.importorskip("onnxscript", reason="onnxscript (abnet[export]) not installed")
    from abnet.export import export_filter

    path, _ = export_filter(_disc_filter(), tmp_path_factory.mktemp("flt") / f"d.{request.param}",
                            format=request.param, check=50)
    return path


@pytest.fixture(scope="module")
def disc_pt2(tmp_path_factory):
    from abnet.export import export_filter

    return export_filter(_disc_filter(), tmp_path_factory.mktemp("disc") / "d.pt2",
                         format="pt2", check=0)[0]


@pytest.mark.parametrize(("x", "u_nom", "error", "fragment"), [
    (torch.zeros(2, 3, dtype=F64), torch.zeros(2, 2, dtype=F64), ValueError,
     r"x must be a \(B, 2\) torch.float64 tensor for d\.\w+, got \(2, 3\)"),
    (torch.zeros(2, 2, dtype=F64), torch.zeros(2, 2), ValueError,
     r"u_nom must be a \(B, 2\) torch.float64 tensor .* got \(2, 2\) torch.float32"),
    (torch.zeros(2, 2, dtype=F64), torch.zeros(3, 2, dtype=F64), ValueError,
     "x and u_nom must have the same batch, got 2 and 3"),
    ([[0.0, 0.0]], torch.zeros(1, 2, dtype=F64), TypeError, "x must be a torch.Tensor"),
], ids=["state-size", "float32", "batch", "list"])
def test_a_loaded_filter_checks_its_inputs(filter_file, x, u_nom, error, fragment):
    with pytest.raises(error, match=fragment):
        load_exported(filter_file)(x, u_nom)


def test_a_filter_file_maps_bad_rows_to_the_fallback(filter_file):
    """Non-finite inputs, and a finite state whose HOCBF row overflows (b = 1e600): u = 0 and
    feasible False, as the eager filter; an empty batch gives empty outputs."""
    x = torch.tensor([[1e300, 0.0], [NAN, 0.0], [0.0, 2.0], [0.0, 2.0]], dtype=F64)
    u_nom = torch.tensor([[1.0, 1.0], [1.0, 1.0], [0.0, INF], [0.0, -10.0]], dtype=F64)
    u, ok = load_exported(filter_file)(x, u_nom)
    assert u[:3].tolist() == [[0.0, 0.0]] * 3 and ok.tolist() == [False, False, False, True]
    u_ref, ref = _disc_filter()(x, u_nom)
    assert torch.equal(ref.feasible, ok) and (u - u_ref).abs().max() <= 1e-12
    u, ok = load_exported(filter_file)(torch.zeros(0, 2, dtype=F64),
                                       torch.zeros(0, 2, dtype=F64))
    assert tuple(u.shape) == (0, 2) and tuple(ok.shape) == (0,) and ok.dtype == torch.bool


def test_a_filter_program_without_its_record_loads_by_its_input_names(tmp_path):
    from abnet.export import SafetyFilterGraph

    program = torch.export.export(SafetyFilterGraph(_disc_filter()),
                                  (torch.zeros(2, 2, dtype=F64), torch.zeros(2, 2, dtype=F64)))
    plain = tmp_path / "plain.pt2"
    torch.export.save(program, str(plain))
    with pytest.raises(ValueError, match="has no abnet export record"):
        load_exported(plain)
    # (a static batch of 2, as traced)
    u, ok = load_exported(plain, format="pt2")(torch.tensor([[0.0, 2.0]] * 2, dtype=F64),
                                               torch.tensor([[0.0, -10.0]] * 2, dtype=F64))
    torch.testing.assert_close(u, torch.tensor([[0.0, -1.5]] * 2, dtype=F64))


@pytest.mark.parametrize(("change", "fragment"), [
    ({"kind": "planner"}, "its abnet record names the kind 'planner', not one of policy, "
                          "filter"),
    ({"kind": "policy"}, r"its inputs are not the \(B, n\) state and \(B, g\) goal"),
    ({"control_dim": 3}, r"its abnet record \(dtype, state_dim, control_dim\) = "
                         r"\('float64', 2, 3\) disagrees"),
], ids=["unknown-kind", "says-policy", "control_dim"])
def test_a_filter_record_that_disagrees_is_refused(disc_pt2, tmp_path, change, fragment):
    _rewrite_record(disc_pt2, tmp_path / "e.pt2", **change)
    with pytest.raises(ValueError, match=fragment):
        load_exported(tmp_path / "e.pt2")


def test_filter_export_arguments_are_checked(tmp_path):
    from abnet.export import SafetyFilterGraph, export_filter

    filt = _disc_filter()
    out = tmp_path / "d.pt2"
    with pytest.raises(TypeError, match="filt must be an abnet.cbf.SafetyFilter, got str"):
        export_filter("robot2d", out, format="pt2")
    with pytest.raises(ValueError, match="dtype must be torch.float32 or torch.float64"):
        SafetyFilterGraph(filt, torch.float16)
    with pytest.raises(ValueError, match=r"states must have shape \(N, 2\) with N >= 1 for "
                                         r"this filter, got \(5, 3\)"):
        export_filter(filt, out, format="pt2", states=torch.zeros(5, 3, dtype=F64))
    with pytest.raises(ValueError, match=r"states must have shape \(N, 2\).* got \(0, 2\)"):
        export_filter(filt, out, format="pt2", states=torch.zeros(0, 2, dtype=F64))
    with pytest.raises(TypeError, match=r"controls must be a floating-point torch.Tensor of "
                                        r"shape \(N, 2\), got list"):
        export_filter(filt, out, format="pt2", controls=[[0.0, 0.0]])
    with pytest.raises(ValueError, match="states and controls must have the same number of "
                                         "rows, got 4 and 3"):
        export_filter(filt, out, format="pt2", states=torch.zeros(4, 2, dtype=F64),
                      controls=torch.zeros(3, 2, dtype=F64))
    with pytest.raises(ValueError, match=r"env has state and control sizes \(4, 2\) but the "
                                         r"filter \(2, 2\)"):
        from abnet.envs import Robot2D

        export_filter(filt, out, format="pt2", env=Robot2D())
    with pytest.raises(ValueError, match="env must be an abnet.envs.Robot2D or Manipulator "
                                         "to draw check states around, got str; pass states="):
        export_filter(filt, out, format="pt2", env="robot2d")
    with pytest.raises(ValueError, match="format must be one of onnx, pt2, aoti"):
        export_filter(filt, out, format="tflite")
    assert list(tmp_path.iterdir()) == []  # all refused before any work
