import os

import pytest
import torch

from abnet.train._checkpoint import load_checkpoint, save_checkpoint
from abnet.train._kde import kde_mode
from abnet.train._loop import Split, TrainConfig, fit, parameter_digest
from abnet.train._models import build_policy, model_names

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


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    path = save_checkpoint({"a": 1}, tmp_path)
    assert load_checkpoint(tmp_path) == {"a": 1}

    def broken(obj, handle):
        handle.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint({"a": 2}, tmp_path)
    monkeypatch.undo()
    assert load_checkpoint(path) == {"a": 1}
    assert sorted(os.listdir(tmp_path)) == ["checkpoint.pt"]  # no temp file left behind
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        load_checkpoint(tmp_path / "missing")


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
