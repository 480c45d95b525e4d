"""Bad input of abnet.export: non-finite states, finite states whose QPs eager control refuses,
failed or interrupted writes, the output lock, files without (or with a false) abnet record,
damaged files, an output over the input checkpoint or named for another format."""

import errno
import fcntl
import json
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


def _policy(model="abnet", options=None):
    t = get_task("robot2d")
    env = t.make_env()
    torch.manual_seed(0)
    heads = 2 if model in ("abnet", "bnet-up") else None
    policy = build_policy(model, t.hocbf(env), env.obs_dim, hidden=(8,), heads=heads,
                          options=options)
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
    assert _leftovers(tmp_path, {"p.pt2"}) == []  # no temporary file, no lock file left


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
    assert _leftovers(tmp_path, {"p.pt2"}) == []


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
    assert _leftovers(tmp_path, {"p.pt2"}) == [".p.pt2.lock"]  # the other export's, kept
    export_policy(small, out, format="pt2", check=0)  # released (its file left): written
    assert load_exported(out) is not None
    assert _leftovers(tmp_path, {"p.pt2"}) == []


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
    with pytest.raises(ValueError, match=r"junk.onnx is damaged, or is not a file abnet export "
                                         r"writes: it is neither a .pt2 archive nor an ONNX "
                                         r"model \(wire type 6 at byte 0\); export it again"):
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


# ------------------------------------------- finite inputs that eager control refuses

# finite states and goals whose QP data overflow (b = inf, A = inf) in the eager control,
# which raises, while the files said feasible = True with u ~ 1e153
REFUSED = [([40.0, 15.0, 1.0, 1e155], [0.5]), ([40.0, 15.0, 1.0, -1e300], [0.5]),
           ([1e160] * 4, [1e160]), ([-1e200] * 4, [-1e200])]


def test_finite_inputs_that_control_refuses_are_infeasible_with_zero_control(exported,
                                                                             abnet_policy):
    s = torch.tensor([state for state, _ in REFUSED] + [[35.0, 12.0, 1.0, 2.0]], dtype=F64)
    g = torch.tensor([goal for _, goal in REFUSED] + [[2.0]], dtype=F64)
    k = len(REFUSED)
    for i in range(k):
        with pytest.raises(ValueError, match="must be finite, received a tensor"):
            abnet_policy.control(s[i:i + 1], g[i:i + 1])
    u, feasible = load_exported(exported[1])(s, g)
    assert u[:k].tolist() == [[0.0, 0.0]] * k and feasible[:k].tolist() == [False] * k
    u_ref, info = abnet_policy.control(s[k:], g[k:], return_info=True)  # the row beside them
    torch.testing.assert_close(u[k:], u_ref, rtol=1e-9, atol=1e-9)
    assert feasible[k:].tolist() == info.feasible.tolist() == [True]


@pytest.mark.parametrize(("model", "options", "state", "goal", "refusal"), [
    ("dfb", None, [40.0, 15.0, 1.0, 1e155], [0.5], "b must be finite"),
    ("bnet-up", None, [40.0, 15.0, 1.0, 1e155], [0.5], "b must be finite"),
    ("abnet", {"learn_H": True}, [-1e20] * 4, [-1e20],
     "H must be positive definite to float64 accuracy"),
], ids=["dfb", "bnet-up", "singular-H"])
def test_each_model_graph_refuses_what_its_control_refuses(model, options, state, goal,
                                                           refusal):
    """The QP of each model's graph (dfb's single QP, the KDE fusion of bnet-up, a learned
    H that solve_qp finds singular) masks what eager control raises for."""
    trained = _policy(model, options)
    s = torch.tensor([state, [35.0, 12.0, 1.0, 2.0]], dtype=F64)
    g = torch.tensor([goal, [2.0]], dtype=F64)
    with pytest.raises(ValueError, match=refusal):
        trained.control(s[:1], g[:1])
    u, feasible = SafePolicyGraph(trained)(s, g)
    assert u[0].tolist() == [0.0, 0.0] and not bool(feasible[0])
    u_ref, info = trained.control(s[1:], g[1:], return_info=True)
    torch.testing.assert_close(u[1:], u_ref, rtol=1e-9, atol=1e-9)
    assert bool(feasible[1]) == bool(info.feasible[0])


def test_a_filter_row_its_solver_refuses_gets_the_fallback(tmp_path):
    """The row 0.01 u_1 <= 1e308: its b over its row's scale is beyond the float64 range, and
    the eager filter's solve_qp raises; the graph and its file said feasible with u = u_nom."""
    from abnet.cbf import HOCBF, ControlAffineSystem, SafetyConstraint, SafetyFilter
    from abnet.export import SafetyFilterGraph, export_filter

    system = ControlAffineSystem(
        lambda x: torch.zeros_like(x),
        lambda x: torch.eye(2, dtype=x.dtype).expand(*x.shape[:-1], 2, 2),
        state_dim=2, control_dim=2)
    far = SafetyFilter(HOCBF(system, SafetyConstraint(lambda x: 1.0 - 0.01 * x[..., 0])),
                       penalties=1e308)
    x = torch.tensor([[0.0, 0.0], [0.0, 0.0]], dtype=F64)
    u_nom = torch.tensor([[1.0, 1.0]], dtype=F64).expand(2, 2)
    with pytest.raises(ValueError, match="b must be within the float64 range of A's rows"):
        far(x, u_nom)
    path, _ = export_filter(far, tmp_path / "far.pt2", format="pt2", check=0)
    for run in (SafetyFilterGraph(far), load_exported(path)):
        u, feasible = run(x, u_nom)
        assert u.tolist() == [[0.0, 0.0]] * 2 and feasible.tolist() == [False, False]


# ------------------------------------------------------------------------- damaged files

def _damage(path, tmp_path, how):
    data = bytearray(path.read_bytes())
    if how == "half":
        data = data[:len(data) // 2]
    else:  # a byte flipped at a third, half or two thirds of the file
        data[len(data) * int(how[-1]) // 6] ^= 0xFF
    damaged = tmp_path / f"damaged{path.suffix}"
    damaged.write_bytes(bytes(data))
    return damaged


@pytest.mark.parametrize("how", ["half", "flip-2", "flip-3", "flip-4"])
def test_a_damaged_file_is_refused_as_damaged(exported, tmp_path, how):
    """A truncated or corrupted file is named as damaged, with or without format=; the
    message never offers format= as a way past the check (it used to, for a truncated
    .pt2: "pass format= explicitly if you trust the file")."""
    fmt, path = exported
    damaged = _damage(path, tmp_path, how)
    for format in (None, fmt):
        with pytest.raises(ValueError, match="is damaged") as err:
            load_exported(damaged, format=format)
        assert str(damaged) in str(err.value) and "format=" not in str(err.value)
        assert "trust" not in str(err.value)


@pytest.mark.parametrize("exported", ["onnx"], indirect=True)  # (.pt2 archives have CRCs)
def test_an_onnx_file_checks_its_model_against_its_record(exported, tmp_path):
    """The record's checksum is of the model without the record: the written file agrees,
    and a model whose weights were changed (a valid protobuf) does not."""
    path = exported[1]
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    record = json.loads({p.key: p.value for p in model.metadata_props}["abnet"])
    assert len(record["onnx_sha256"]) == 64
    tensor = max(model.graph.initializer, key=lambda t: len(t.raw_data))
    values = numpy_helper.to_array(tensor).copy()
    values.flat[0] += 1.0
    tensor.CopyFrom(numpy_helper.from_array(values, tensor.name))
    edited = tmp_path / "edited.onnx"
    onnx.save(model, str(edited))
    with pytest.raises(ValueError, match=r"edited.onnx is damaged \(its ONNX model does not "
                                         r"match the checksum in its abnet record\)"):
        load_exported(edited)


# ---------------------------------------------------------------- the lock file, the folder

def test_no_lock_file_survives_an_export(small, tmp_path, monkeypatch):
    import abnet.export._export as export

    out = tmp_path / "p.pt2"
    modes = []
    write = export._write

    def watched(*args):
        modes.append(os.stat(tmp_path / ".p.pt2.lock").st_mode & 0o777)  # held while writing
        write(*args)

    monkeypatch.setattr(export, "_write", watched)
    export_policy(small, out, format="pt2", check=5)
    assert modes == [0o600] and _leftovers(tmp_path, set()) == ["p.pt2"]
    before = out.read_bytes()

    def failing(*args):
        write(*args)
        raise RuntimeError("AOTInductor could not compile the program")

    monkeypatch.setattr(export, "_write", failing)
    with pytest.raises(RuntimeError, match="could not compile"):
        export_policy(small, out, format="pt2", check=0)
    assert out.read_bytes() == before and _leftovers(tmp_path, set()) == ["p.pt2"]
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(RuntimeError, match="could not compile"):
        export_policy(small, empty / "q.pt2", format="pt2", check=0)
    assert list(empty.iterdir()) == []  # the folder as it was


def test_a_lock_file_removed_and_made_again_by_others_is_locked_anew(small, tmp_path,
                                                                      monkeypatch):
    """The export that held the lock removed it after this one opened it, and a third export
    made and locked a new one: locking the removed file would lock nothing (both would
    write), so this export looks at the new file, finds it held and is refused."""
    import abnet.export._export as export

    out = tmp_path / "p.pt2"
    lock = tmp_path / ".p.pt2.lock"
    lock.write_bytes(b"")
    flock, held = fcntl.flock, []

    def others_first(fd, operation):
        if not held:  # the first holder ends (removes its lock), a third export begins
            os.unlink(lock)
            held.append(os.open(lock, os.O_WRONLY | os.O_CREAT, 0o600))
            flock(held[0], fcntl.LOCK_EX)
        return flock(fd, operation)

    monkeypatch.setattr(export.fcntl, "flock", others_first)
    try:
        with pytest.raises(ValueError, match="being written by another export"):
            export_policy(small, out, format="pt2", check=0)
    finally:
        for fd in held:
            os.close(fd)
    assert not out.exists() and _leftovers(tmp_path, set()) == [".p.pt2.lock"]  # the third's


# ------------------------------------------------------- an out named for another format

@pytest.mark.parametrize(("format", "name", "fragment"), [
    ("onnx", "x.pt2", r"out \S*x.pt2 does not match format onnx: the file name of an ONNX "
                      r"model must end in .onnx, got .pt2 \(name it x.onnx, or export with "
                      r"format pt2 or aoti\)"),
    ("pt2", "x.onnx", r"x.onnx does not match format pt2: the file name of a torch.export "
                      r"program must end in .pt2, got .onnx \(name it x.pt2, or export with "
                      r"format onnx\)"),
    ("aoti", "x.onnx", r"x.onnx does not match format aoti: .* must end in .pt2, got .onnx"),
    ("pt2", "x", r"out \S*x does not match format pt2: .* got no extension \(name it x.pt2\)"),
], ids=["onnx-as-pt2", "pt2-as-onnx", "aoti-as-onnx", "no-extension"])
def test_an_out_named_for_another_format_is_refused_before_any_work(small, tmp_path,
                                                                     monkeypatch, format, name,
                                                                     fragment):
    """``--format onnx --out x.pt2`` wrote an ONNX model named .pt2 (and pt2 one named
    .onnx): refused, by the functions and the command, before any tracing or loading."""
    import abnet.export._export as export
    from abnet.export import export_filter

    def no_work(*args, **kwargs):
        raise AssertionError("traced before the name was checked")

    monkeypatch.setattr(export, "_trace", no_work)
    monkeypatch.setattr("abnet.export._filter._trace", no_work)
    with pytest.raises(ValueError, match=fragment):
        export_policy(small, tmp_path / name, format=format)
    with pytest.raises(ValueError, match=fragment):
        export_filter(_disc_filter(), tmp_path / name, format=format)
    assert list(tmp_path.iterdir()) == []


def test_cli_refuses_an_out_named_for_another_format_before_any_work(tmp_path, capsys):
    marker = tmp_path / "imported"
    user = tmp_path / "filters.py"  # importing it would run its code
    user.write_text(f"open({str(marker)!r}, 'w').close()\nFILTER = None\n")
    for source, format, out in ((["--filter", f"{user}:FILTER"], "onnx", "f.pt2"),
                                (["--filter", "robot2d"], "pt2", "f.onnx"),
                                (["--checkpoint", "pretrained:robot2d/bnet"], "aoti", "p.onnx")):
        code = main(["export", *source, "--format", format, "--out", str(tmp_path / out),
                     "--check", "0"])
        err = capsys.readouterr().err
        assert code == 2 and err.startswith("error: ") and err.count("\n") == 1
        assert f"--out {tmp_path / out} does not match --format {format}" in err
    assert not marker.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["filters.py"]


# ------------------------------------------------------- inputs that require grad

@pytest.mark.parametrize("exported", ["onnx"], indirect=True)  # (pt2 ran them already)
def test_the_loaded_file_takes_inputs_that_require_grad(exported):
    """The ONNX runner raised torch's "Can't call numpy() on Tensor that requires grad": the
    inputs are read as values (a file gives no gradients)."""
    run = load_exported(exported[1])
    s = torch.tensor([[35.0, 12.0, 1.0, 2.0], [42.0, 14.0, 0.5, 1.0]], dtype=F64)
    g = torch.tensor([[2.0], [-1.0]], dtype=F64)
    u, feasible = run(s.clone().requires_grad_(), g.clone().requires_grad_())
    assert not u.requires_grad and not feasible.requires_grad
    u_plain, feasible_plain = run(s, g)
    assert torch.equal(u, u_plain) and torch.equal(feasible, feasible_plain)
