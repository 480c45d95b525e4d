import os

import pytest
import torch

from abnet.checkpoint import load_checkpoint
from abnet.models import build_policy, kde_mode, model_names
from abnet.train._loop import Split, TrainConfig, fit, parameter_digest

HIDDEN = (8, 8)


def _build(hocbf, name, seed, heads=None, **kw):
    torch.manual_seed(seed)
    return build_policy(name, hocbf, 2, hidden=HIDDEN, heads=heads, **kw)


def _cfg(epochs, seed=0):
    return TrainConfig(epochs=epochs, batch_size=16, seed=seed, progress=False)


@pytest.mark.parametrize("name", ["bnet", "abnet-sc", "e2e-mcd"])
def test_resume_equals_uninterrupted(tmp_path, toy_hocbf, toy_split, name):
    heads = 1 if name == "bnet" else 3
    full = _build(toy_hocbf, name, 0, heads)
    ref = fit(full, toy_split, config=_cfg(2), out=tmp_path / "full")
    part = _build(toy_hocbf, name, 0, heads)

    def kill(record):
        raise KeyboardInterrupt  # the run dies after its first epoch's checkpoint

    with pytest.raises(KeyboardInterrupt):
        fit(part, toy_split, config=_cfg(2), out=tmp_path / "part", on_epoch=kill)
    state = load_checkpoint(tmp_path / "part")
    assert state["epoch"] == 1 and not state["finalized"]
    # a fresh process: different initialisation, everything comes from the checkpoint
    again = _build(toy_hocbf, name, 99, heads)
    res = fit(again, toy_split, config=_cfg(2), out=tmp_path / "part", resume=True)
    assert res.resumed_from == 1
    assert parameter_digest(again) == parameter_digest(full)
    assert [h["train_loss"] for h in res.history] == [h["train_loss"] for h in ref.history]
    # resuming a finished run is a no-op that loads the finished model
    done = _build(toy_hocbf, name, 5, heads)
    res2 = fit(done, toy_split, config=_cfg(2), out=tmp_path / "part", resume=True)
    assert parameter_digest(done) == parameter_digest(full) and res2.resumed_from == 2


def test_same_seed_same_result_other_seed_differs(toy_hocbf, toy_split):
    digests = []
    for seed in (0, 0, 1):
        p = _build(toy_hocbf, "abnet", seed, 2)
        fit(p, toy_split, config=_cfg(1, seed=seed))
        digests.append(parameter_digest(p))
    assert digests[0] == digests[1] != digests[2]


def test_training_reduces_loss(toy_hocbf, toy_split):
    p = _build(toy_hocbf, "e2e", 0)
    res = fit(p, toy_split, config=TrainConfig(epochs=30, batch_size=16, progress=False, lr=1e-2))
    assert res.history[-1]["val_loss"] < 0.2 * res.history[0]["val_loss"]


def test_resume_with_other_model_is_refused(tmp_path, toy_hocbf, toy_split):
    fit(_build(toy_hocbf, "abnet", 0, 2), toy_split, config=_cfg(1), out=tmp_path)
    with pytest.raises(ValueError, match="resume with the same --model"):
        fit(_build(toy_hocbf, "abnet", 0, 3), toy_split, config=_cfg(2), out=tmp_path, resume=True)
    with pytest.raises(ValueError, match="resume=True needs out="):
        fit(_build(toy_hocbf, "e2e", 0), toy_split, config=_cfg(1), resume=True)


def test_abnet_sc_is_tied_and_fused_by_eq10(toy_hocbf, toy_split):
    p = _build(toy_hocbf, "abnet-sc", 0, 3)
    assert p.net.lower == "per_head" and p.net.lower_branch.heads == 3
    res = fit(p, toy_split, config=_cfg(1))
    assert p.net.lower == "shared" and p.net.lower_branch.heads == 1 and p.finalized
    losses = torch.tensor(res.finalize["head_losses"])
    expected = (1 / losses) / (1 / losses).sum()
    torch.testing.assert_close(p.net.weights.detach(), expected.to(p.net.weights.dtype))
    # the losses are those of the tied heads on the validation data
    with torch.no_grad():
        out = p.act(toy_split.x, toy_split.z)
    per_head = (out.members - toy_split.u).square().mean(dim=(1, 2))
    torch.testing.assert_close(per_head, losses.to(per_head.dtype))
    # the ABNet output is certified once tied; checked by hand for the double integrator
    # (b = 1 - pos, linear class K): psi_1 = -vel + p_1 b, and the fused control's margin
    # -u - p_1 vel + p_2 psi_1 with p_2 the fused top penalty
    with torch.no_grad():
        u, info = p.net(toy_split.x, toy_split.z, return_info=True)
    pos, vel = toy_split.x[:, 0].double(), toy_split.x[:, 1].double()
    p1, p2 = info.lower[:, 0, 0].double(), info.fused_top[:, 0].double()
    psi1 = -vel + p1 * (1.0 - pos)
    margin = -u[:, 0].double() - p1 * vel + p2 * psi1
    tol = 1e-5 * (1.0 + float(margin.abs().max()))
    heads_ok = (info.u_heads.abs() <= 3.0 + 1e-5).all()  # inside the control box
    hand = bool((1.0 - pos >= 0).all() & (psi1 >= 0).all() & (margin >= -tol).all() & heads_ok)
    assert hand and info.certified
    torch.testing.assert_close(info.certificate.margin[:, 0].double(), margin, rtol=0, atol=tol)


def test_member_copies_and_fusions(toy_hocbf, toy_split):
    x, z = toy_split.x[:5], toy_split.z[:5]
    up = _build(toy_hocbf, "bnet-up", 0, 4)
    assert up.input_copies == 4
    out = up.act(x, z)
    torch.testing.assert_close(out.u, kde_mode(out.members))
    dr = _build(toy_hocbf, "e2e-dr", 0, 3)
    zs = torch.stack([z, z + 1, z - 1])
    out = dr.act(x, zs)
    torch.testing.assert_close(out.u, out.members.mean(0))
    torch.testing.assert_close(out.members[1], dr.net(z + 1)[1])
    ab = _build(toy_hocbf, "abnet", 0, 3)
    assert ab.input_copies == 4  # 3 heads + the shared lower-order branch
    with pytest.raises(ValueError, match=r"z must have shape \(B, 2\) or \(4, B, 2\)"):
        ab.act(x, zs)
    mcd = _build(toy_hocbf, "e2e-mcd", 0, 6, options={"dropout": 0.5})
    mcd.eval()
    out = mcd.act(x, z)
    assert out.members.shape == (6, 5, 1) and out.members.std(0).max() > 0  # masks differ


def test_dfb_filter_respects_fixed_hocbf(toy_hocbf, toy_split):
    p = _build(toy_hocbf, "dfb", 0)
    with torch.no_grad():
        p.net.biases[-1].fill_(50.0)  # a reference control pushing into the wall
        u = p(toy_split.x, toy_split.z)
    lower = torch.ones(len(toy_split), 1, 1)
    margin = toy_hocbf.terms(toy_split.x, lower).margin(u, torch.ones(len(toy_split), 1))
    assert margin.min() > -1e-4
    assert u.max() <= 3.0 + 1e-5


def test_registry_errors(toy_hocbf):
    assert model_names() == ("e2e", "e2e-mcd", "e2e-dr", "dfb", "bnet", "bnet-up", "abnet",
                             "abnet-sc")
    with pytest.raises(ValueError, match="model must be one of e2e, e2e-mcd"):
        build_policy("mlp", toy_hocbf, 2, hidden=HIDDEN)
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['foo'\] for model 'abnet'"):
        build_policy("abnet", toy_hocbf, 2, hidden=HIDDEN, options={"foo": 1})
    with pytest.raises(ValueError, match="heads must be 1 for 'bnet'"):
        build_policy("bnet", toy_hocbf, 2, hidden=HIDDEN, heads=2)
    with pytest.raises(ValueError, match="epochs must be an int >= 0"):
        TrainConfig(epochs=-1)
    with pytest.raises(ValueError, match="x, z and u must have the same number of rows"):
        Split(torch.zeros(3, 2), torch.zeros(3, 2), torch.zeros(2, 1))


# --------------------------------------------------------- checkpoints: safe loading, resume


class _RunsCode:
    """Unpickling this object creates ``marker``: a stand-in for a malicious payload."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').close()",))


def _malicious_checkpoint(path, marker, **fields):
    """A checkpoint file that runs code when loaded with ``weights_only=False``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({**fields, "payload": _RunsCode(marker)}, path)
    return path


def test_malicious_checkpoint_is_refused_not_run(tmp_path, toy_hocbf, toy_split):
    from abnet import _errors
    from abnet.checkpoint import FORMAT, load_driving_model
    from abnet.train import load_policy

    marker = tmp_path / "ran"
    probe = _malicious_checkpoint(tmp_path / "probe.pt", marker)
    torch.load(probe, weights_only=False)  # the file is live: a plain load runs its payload
    assert marker.is_file()
    marker.unlink()

    run = tmp_path / "run"
    _malicious_checkpoint(run / "checkpoint.pt", marker, format=FORMAT, epoch=1)
    for load in (load_checkpoint, load_policy, load_driving_model):
        with pytest.raises(_errors.CheckpointError, match=r"exec.*was not loaded"):
            load(run)
    with pytest.raises(ValueError, match="was not loaded"):
        fit(_build(toy_hocbf, "e2e", 0), toy_split, config=_cfg(2), out=run, resume=True)
    assert not marker.exists()


def test_fresh_fit_into_a_checkpoint_folder_needs_overwrite(tmp_path, toy_hocbf, toy_split):
    first = _build(toy_hocbf, "e2e", 0)
    fit(first, toy_split, config=_cfg(1), out=tmp_path)
    digest = parameter_digest(first)
    with pytest.raises(ValueError, match=r"already holds a checkpoint .*resume=True .*"
                                         r"overwrite=True"):
        fit(_build(toy_hocbf, "e2e", 1), toy_split, config=_cfg(1, seed=1), out=tmp_path)
    assert parameter_digest(_restored(tmp_path, toy_hocbf)) == digest  # untouched
    other = _build(toy_hocbf, "e2e", 1)
    fit(other, toy_split, config=_cfg(1, seed=1), out=tmp_path, overwrite=True)
    assert parameter_digest(_restored(tmp_path, toy_hocbf)) == parameter_digest(other) != digest


def _restored(folder, hocbf):
    policy = _build(hocbf, "e2e", 0)
    policy.load_state_dict(load_checkpoint(folder)["model_state"])
    return policy


def _killed_after_first_epoch(tmp_path, toy_hocbf, toy_split, epochs=2):
    def kill(record):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit(_build(toy_hocbf, "e2e", 0), toy_split, config=_cfg(epochs), out=tmp_path,
            on_epoch=kill)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"lr": 1e-2}, r"lr \(--lr\) is 0.001 in the checkpoint, 0.01 in this run"),
        ({"batch_size": 8}, r"batch_size \(--batch-size\) is 16 in the checkpoint, 8 in this"),
        ({"seed": 4}, r"seed \(--seed\) is 0 in the checkpoint, 4 in this run"),
        ({"epochs": 0}, r"epochs \(--epochs\) 0 ends before the checkpoint's epoch 1"),
        ({"data": True}, r"training / validation data \(--data, --valid\) differ"),
        ({"fused_adam": True},
         r"fused_adam \(--fused-adam\) is None in the checkpoint, True in this run"),
    ],
)
def test_resume_refuses_a_changed_run(tmp_path, toy_hocbf, toy_split, change, message):
    _killed_after_first_epoch(tmp_path, toy_hocbf, toy_split)
    before = load_checkpoint(tmp_path)
    settings = {"epochs": 2, "batch_size": 16, "seed": 0, "lr": 1e-3, "progress": False}
    data = toy_split
    if change.pop("data", False):
        data = toy_split.take(torch.arange(len(toy_split) - 1))  # one sample less
    settings.update(change)
    with pytest.raises(ValueError, match=message):
        fit(_build(toy_hocbf, "e2e", 0), data, config=TrainConfig(**settings), out=tmp_path,
            resume=True)
    after = load_checkpoint(tmp_path)
    assert after["epoch"] == before["epoch"] == 1
    assert all(torch.equal(after["model_state"][k], v) for k, v in before["model_state"].items())


def test_fused_adam_is_adam_and_its_runs_resume_only_as_fused(tmp_path, toy_hocbf, toy_split):
    fused_cfg = TrainConfig(epochs=2, batch_size=16, progress=False, fused_adam=True)
    plain = _build(toy_hocbf, "abnet", 0, 3)
    fit(plain, toy_split, config=_cfg(2))
    fused = _build(toy_hocbf, "abnet", 0, 3)
    fit(fused, toy_split, config=fused_cfg, out=tmp_path / "full")
    # the same update rounded otherwise: equal up to rounding after 2 epochs of 3 steps
    for (name, a), b in zip(plain.named_parameters(), fused.parameters(), strict=True):
        torch.testing.assert_close(b, a, rtol=1e-6, atol=1e-9, msg=name)
    assert load_checkpoint(tmp_path / "full")["plan"]["fused_adam"] is True
    # killed after epoch 1 and resumed as fused: the uninterrupted fused run, bit for bit
    part = _build(toy_hocbf, "abnet", 0, 3)

    def kill(record):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit(part, toy_split, config=fused_cfg, out=tmp_path / "part", on_epoch=kill)
    with pytest.raises(ValueError, match=r"fused_adam \(--fused-adam\) is True in the "
                                         r"checkpoint, None in this run"):
        fit(_build(toy_hocbf, "abnet", 0, 3), toy_split, config=_cfg(2), out=tmp_path / "part",
            resume=True)
    again = _build(toy_hocbf, "abnet", 7, 3)
    fit(again, toy_split, config=fused_cfg, out=tmp_path / "part", resume=True)
    assert parameter_digest(again) == parameter_digest(fused)
    with pytest.raises(ValueError, match="fused_adam must be a bool"):
        TrainConfig(fused_adam=1)


def test_resume_may_grow_epochs_and_records_them(tmp_path, toy_hocbf, toy_split):
    straight = _build(toy_hocbf, "e2e", 0)
    ref = fit(straight, toy_split, config=_cfg(3))
    _killed_after_first_epoch(tmp_path, toy_hocbf, toy_split, epochs=2)
    again = _build(toy_hocbf, "e2e", 9)
    res = fit(again, toy_split, config=_cfg(3), out=tmp_path, resume=True)
    assert parameter_digest(again) == parameter_digest(straight)
    assert [h["train_loss"] for h in res.history] == [h["train_loss"] for h in ref.history]
    state = load_checkpoint(tmp_path)
    assert state["train_config"]["epochs"] == 3 and state["epoch"] == 3


def test_driving_checkpoints_resume_only_the_same_run(tmp_path, driving_episodes):
    import shutil

    from abnet import _errors
    from abnet.train._driving import train_driving

    out = tmp_path / "bnet"
    kw = dict(heads=1, epochs=1, batch_size=2, seq_len=4, progress=False)
    first = train_driving("bnet", out=out, data=driving_episodes, **kw)
    stamp = os.stat(out / "checkpoint.pt").st_mtime_ns
    # the same episodes in another folder are the same data: the finished run is returned
    copy = tmp_path / "copy"
    shutil.copytree(driving_episodes, copy)
    again = train_driving("bnet", out=out, data=copy, **kw)
    assert again.history == first.history and os.stat(out / "checkpoint.pt").st_mtime_ns == stamp
    with pytest.raises(ValueError, match=r"holds a checkpoint of another run \(lr \(--lr\) is "
                                         r"0.001 in the checkpoint, 0.01 in this run\).*"
                                         r"--overwrite"):
        train_driving("bnet", out=out, data=copy, lr=1e-2, **kw)
    with pytest.raises(ValueError, match="already holds a checkpoint"):
        train_driving("bnet", out=out, data=copy, resume=False, **kw)
    with pytest.raises(FileNotFoundError, match="--resume: no checkpoint.pt in"):
        train_driving("bnet", out=tmp_path / "none", data=copy, resume=True, **kw)
    assert os.stat(out / "checkpoint.pt").st_mtime_ns == stamp  # all refused before writing
    replaced = train_driving("bnet", out=out, data=copy, lr=1e-2, overwrite=True, **kw)
    assert load_checkpoint(out)["plan"]["lr"] == 1e-2 and replaced.history != first.history

    marker = tmp_path / "ran"
    _malicious_checkpoint(out / "checkpoint.pt", marker, format="abnet.driving_model/1")
    with pytest.raises(_errors.CheckpointError, match="was not loaded"):
        train_driving("bnet", out=out, data=copy, **kw)
    train_driving("bnet", out=out, data=copy, overwrite=True, **kw)  # replaced, not loaded
    assert not marker.exists() and load_checkpoint(out)["finalized"]


def test_driving_training_stops_on_a_non_finite_loss(tmp_path, driving_episodes):
    from abnet._errors import NonFiniteLossError
    from abnet.train._driving import train_driving

    out = tmp_path / "inf"
    # lr = inf is refused up front; a stop on a non-finite loss, with a finite lr
    with pytest.raises(ValueError, match=r"lr must be a positive finite number <= 1e\+30"):
        train_driving("bnet", out=out, data=driving_episodes, heads=1, epochs=1, batch_size=2,
                      seq_len=4, lr=float("inf"), progress=False)
    assert not (out / "checkpoint.pt").exists()
    with pytest.raises(NonFiniteLossError, match=r"not finite .*epoch 1"):
        train_driving("e2e-dr", out=out, data=driving_episodes, heads=1, epochs=1,
                      batch_size=2, seq_len=4, lr=1e30, progress=False)
    assert not (out / "checkpoint.pt").exists()


class _Pairs:
    """A TrainData of one's own: batches of row pairs, for a model with its own loss."""

    def __init__(self, split):
        self.split = split

    def __len__(self):
        return len(self.split) // 2

    def batches(self, batch_size, generator):
        return torch.randperm(len(self), generator=generator).split(batch_size)

    def inputs(self, index):
        rows = torch.cat([2 * index, 2 * index + 1])
        return self.split.inputs(rows)

    def validation_loss(self, model, chunk):
        return self.split.validation_loss(model, chunk)

    def finalize(self, model):
        return self.split.finalize(model)

    def digest(self):
        return "pairs-" + self.split.digest()


def test_fit_takes_any_train_data_and_resumes_it_exactly(tmp_path, toy_hocbf, toy_split):
    data = _Pairs(toy_split)
    straight = _build(toy_hocbf, "bnet", 0)
    ref = fit(straight, data, config=_cfg(3))
    assert len(ref.history) == 3 and ref.history[-1]["val_loss"] < ref.history[0]["val_loss"]

    def kill(record):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit(_build(toy_hocbf, "bnet", 0), data, config=_cfg(3), out=tmp_path, on_epoch=kill)
    again = _build(toy_hocbf, "bnet", 5)
    res = fit(again, data, config=_cfg(3), out=tmp_path, resume=True)
    assert res.resumed_from == 1
    assert parameter_digest(again) == parameter_digest(straight)
    assert [h["train_loss"] for h in res.history] == [h["train_loss"] for h in ref.history]
    # the same rows as a plain Split are other data: resuming on them is refused
    with pytest.raises(ValueError, match=r"training / validation data \(--data, --valid\) "
                                         "differ"):
        fit(_build(toy_hocbf, "bnet", 0), toy_split, config=_cfg(3), out=tmp_path,
            resume=True)
