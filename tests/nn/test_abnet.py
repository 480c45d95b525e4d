from __future__ import annotations

import numpy as np
import pytest
import torch
from nn_helpers import DT, observations, scramble

from abnet.nn import ABNet, ABNetInfo, BarrierNet, certify


def quadprog_solve(H: np.ndarray, F: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """argmin 1/2 u'Hu + F'u s.t. Au <= b with quadprog (independent reference)."""
    quadprog = pytest.importorskip("quadprog")
    return quadprog.solve_qp(H, -F, -A.T, -b, 0)[0]


def test_shapes_dtypes_and_info(robot_hocbf, make_states):
    torch.manual_seed(0)
    model = ABNet(robot_hocbf, 5, hidden=(16, 8), heads=4, dtype=DT)
    x, z = make_states(7, seed=1), observations(7, seed=2)
    u, info = model(x, z, return_info=True)
    assert isinstance(info, ABNetInfo)
    assert u.shape == (7, 2) and u.dtype == DT
    assert info.u_heads.shape == (4, 7, 2)
    assert info.u_ref.shape == (4, 7, 2)
    assert info.top.shape == (4, 7, 1)
    assert info.lower.shape == (7, 1, 1)
    assert info.weights.shape == (4,)
    assert info.H is None
    assert info.qp.feasible.shape == (4, 7)
    assert info.fused_top.shape == (7, 1)
    assert info.certified is True
    # penalties: 4 * sigmoid, in (0, 4)
    assert (info.top > 0).all() and (info.top < 4).all()
    assert (info.lower > 0).all() and (info.lower < 4).all()
    # eq. (9): u is the weighted sum of the heads; uniform weights at init
    torch.testing.assert_close(info.weights, torch.full((4,), 0.25, dtype=DT))
    torch.testing.assert_close(u, info.u_heads.mean(0), rtol=0, atol=1e-14)
    # without return_info only u
    torch.testing.assert_close(model(x, z), u, rtol=0, atol=0)
    # float32 end to end
    m32 = ABNet(robot_hocbf, 5, hidden=(16, 8), heads=2)
    u32 = m32(x.float(), z.float())
    assert u32.dtype == torch.float32 and u32.shape == (7, 2)


def test_softplus_penalty(robot_hocbf, make_states):
    torch.manual_seed(0)
    model = ABNet(robot_hocbf, 5, hidden=(8,), heads=2, penalty="softplus", penalty_scale=2.0,
                  dtype=DT)
    _, info = model(make_states(3, seed=1), observations(3, seed=2), return_info=True)
    raw = model.trunk(observations(3, seed=2))[..., 2:3]
    torch.testing.assert_close(info.top, 2.0 * torch.nn.functional.softplus(raw))


def test_barriernet_equals_one_head_abnet(robot_hocbf, make_states):
    torch.manual_seed(5)
    bnet = BarrierNet(robot_hocbf, 5, hidden=(16, 8), dtype=DT)
    torch.manual_seed(5)
    abnet = ABNet(robot_hocbf, 5, hidden=(16, 8), heads=1, dtype=DT)
    assert isinstance(bnet, ABNet) and bnet.heads == 1
    x, z = make_states(9, seed=1), observations(9, seed=2)
    u_b, info_b = bnet(x, z, return_info=True)
    u_a = abnet(x, z)
    torch.testing.assert_close(u_b, u_a, rtol=0, atol=0)
    torch.testing.assert_close(u_b, info_b.u_heads[0], rtol=0, atol=0)
    with pytest.raises(TypeError, match="BarrierNet has one head and no 'heads' argument"):
        BarrierNet(robot_hocbf, 5, heads=2)


@pytest.mark.parametrize("learn_H", [False, True])
def test_each_head_equals_independent_quadprog_solve(robot_hocbf_bounded, make_states, learn_H):
    hocbf = robot_hocbf_bounded
    model = scramble(ABNet(hocbf, 5, hidden=(16, 8), heads=3, learn_H=learn_H, dtype=DT), seed=3)
    x, z = make_states(12, seed=4), observations(12, seed=5)
    _, info = model(x, z, return_info=True)
    terms = hocbf.terms(x, info.lower)
    A, b = hocbf.rows(terms, info.top)  # A (B, m, q), b (h, B, m)
    A = A.expand(3, *A.shape)
    active = 0
    for k in range(3):
        for i in range(12):
            if not bool(info.qp.feasible[k, i]):
                continue
            H = np.eye(2) if info.H is None else info.H[k, i].detach().numpy()
            F = -(H @ info.u_ref[k, i].detach().numpy())
            ref = quadprog_solve(H, F, A[k, i].detach().numpy(), b[k, i].detach().numpy())
            np.testing.assert_allclose(info.u_heads[k, i].detach().numpy(), ref, atol=1e-8)
            active += int(not np.allclose(ref, info.u_ref[k, i].detach().numpy(), atol=1e-6))
    assert active >= 3  # the constraints were active in some problems, not only u = u_ref
    if learn_H:
        H = info.H
        torch.testing.assert_close(H, H.transpose(-1, -2))
        assert (torch.linalg.eigvalsh(H) > 0).all()


def test_theorem_3_1_fused_control_is_safe(robot_hocbf_bounded, make_states):
    hocbf = robot_hocbf_bounded
    heads, batch = 6, 200
    model = scramble(ABNet(hocbf, 5, hidden=(16, 8), heads=heads, dtype=DT), seed=11)
    gen = torch.Generator().manual_seed(12)
    with torch.no_grad():  # random convex weights
        model.theta.copy_(2.0 * torch.randn(heads, generator=gen, dtype=DT))
    x, z = make_states(batch, seed=13), observations(batch, seed=14)
    u, info = model(x, z, return_info=True)
    feasible = info.qp.feasible.all(0)
    assert feasible.sum() >= batch // 2
    head_margin = certify(hocbf, x, info.u_heads, info.lower, info.top).margin  # (h, B, J)
    assert head_margin.shape == (heads, batch, 1)
    assert head_margin[:, feasible].min() >= -1e-9
    # the constraint is binding for many heads (the test is not vacuous)
    assert (head_margin[:, feasible].abs() < 1e-7).sum() >= 10
    cert = certify(hocbf, x, u, info.lower, info.fused_top, qp_feasible=feasible)
    margin = cert.margin
    assert margin.shape == (batch, 1)
    assert margin[feasible].min() >= -1e-9
    # the proof's identity: the fused margin is the w-average of the heads' margins
    torch.testing.assert_close(margin, torch.einsum("h,hbj->bj", info.weights, head_margin))
    # the forward pass carries the same certificate; certified needs every sample to hold
    torch.testing.assert_close(info.certificate.margin, margin, rtol=0, atol=0)
    assert torch.equal(info.certificate.failed, cert.failed)
    assert torch.equal(info.certificate.qp_feasible, feasible)
    assert info.certified is bool(cert.holds.all())
    assert bool((cert.holds <= feasible).all())  # an infeasible head never holds


def test_per_head_lower_branch_is_not_certified(robot_hocbf, make_states):
    model = scramble(ABNet(robot_hocbf, 5, hidden=(16, 8), heads=3, lower="per_head", dtype=DT),
                     seed=21)
    assert model.lower_branch.heads == 3 and not model.certifiable
    x, z = make_states(10, seed=22), observations(10, seed=23)
    _, info = model(x, z, return_info=True)
    assert info.lower.shape == (3, 10, 1, 1)
    assert info.certified is False
    # head k's QP uses head k's own lower penalties
    for k in range(3):
        terms = robot_hocbf.terms(x, info.lower[k])
        margin = terms.margin(info.u_heads[k], info.top[k])
        assert margin.min() >= -1e-9
        lower_k = torch.nn.functional.sigmoid(model.lower_branch(z)[k]) * 4
        torch.testing.assert_close(info.lower[k], lower_k.unsqueeze(-1))
    assert not torch.allclose(info.lower[0], info.lower[1])


def test_per_head_observations_route_to_heads(robot_hocbf, make_states):
    torch.manual_seed(31)
    model = ABNet(robot_hocbf, 5, hidden=(16, 8), heads=3, dtype=DT)
    x = make_states(6, seed=32)
    zs = observations(6, seed=33, heads=3)
    z_low = observations(6, seed=34)
    _, info = model(x, zs, z_lower=z_low, return_info=True)
    for k in range(3):  # head k with the shared observation zs[k] gives the same head output
        _, info_k = model(x, zs[k], z_lower=z_low, return_info=True)
        torch.testing.assert_close(info.u_heads[k], info_k.u_heads[k], rtol=0, atol=1e-12)
        torch.testing.assert_close(info.top[k], info_k.top[k], rtol=0, atol=1e-12)
    torch.testing.assert_close(info.lower, model.lower_penalties(z_low), rtol=0, atol=0)
    with pytest.raises(ValueError, match="pass z_lower=... with per-head z"):
        model(x, zs)


def test_relative_degree_one_has_no_lower_branch(integrator_hocbf):
    torch.manual_seed(41)
    model = ABNet(integrator_hocbf, 3, hidden=(8,), heads=2, lower="per_head", dtype=DT)
    assert model.lower_branch is None and model.certifiable
    x = torch.linspace(-0.9, 0.9, 5, dtype=DT).unsqueeze(-1)
    u, info = model(x, torch.randn(5, 3, dtype=DT), return_info=True)
    assert info.lower is None and info.top.shape == (2, 5, 2)
    assert info.certified is True
    cert = certify(integrator_hocbf, x, u, None, info.fused_top)
    assert cert.margin.min() >= -1e-9 and bool(cert.holds.all())
    torch.testing.assert_close(cert.psi[..., 0], torch.cat([1 - x, 1 + x], -1))


def test_gradients_reach_all_parameters(robot_hocbf_bounded, make_states):
    for learn_H, lower in ((False, "shared"), (True, "per_head")):
        model = scramble(
            ABNet(robot_hocbf_bounded, 5, hidden=(16, 8), heads=3, learn_H=learn_H, lower=lower,
                  dtype=DT), seed=51, scale=2.0,
        )
        x, z = make_states(64, seed=52), observations(64, seed=53)
        target = torch.randn(64, 2, dtype=DT, generator=torch.Generator().manual_seed(54))
        (model(x, z) - target).square().mean().backward()
        for name, p in model.named_parameters():
            assert p.grad is not None, name
            assert torch.isfinite(p.grad).all(), name
            assert p.grad.abs().sum() > 0, name


def test_seeded_determinism(robot_hocbf, make_states):
    x, z = make_states(5, seed=61), observations(5, seed=62)
    outs = []
    for _ in range(2):
        torch.manual_seed(63)
        outs.append(ABNet(robot_hocbf, 5, hidden=(8,), heads=4, dtype=DT)(x, z))
    torch.testing.assert_close(outs[0], outs[1], rtol=0, atol=0)


def test_set_weights_from_losses_is_eq_10(robot_hocbf, make_states):
    model = ABNet(robot_hocbf, 5, hidden=(8,), heads=3, dtype=DT)
    w = model.set_weights_from_losses([1.0, 2.0, 4.0])
    expected = torch.tensor([1.0, 0.5, 0.25], dtype=DT) / 1.75
    torch.testing.assert_close(w, expected, rtol=0, atol=1e-15)
    torch.testing.assert_close(model.weights, expected, rtol=0, atol=1e-15)
    _, info = model(make_states(4, seed=1), observations(4, seed=2), return_info=True)
    torch.testing.assert_close(info.weights, expected, rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match=r"shape \(3,\), one per head, got \(2,\)"):
        model.set_weights_from_losses([1.0, 2.0])
    with pytest.raises(ValueError, match="losses must be positive and finite"):
        model.set_weights_from_losses([1.0, 0.0, 2.0])


def test_input_errors(robot_hocbf, make_states):
    model = ABNet(robot_hocbf, 5, hidden=(8,), heads=2, dtype=DT)
    x, z = make_states(4, seed=1), observations(4, seed=2)
    with pytest.raises(ValueError, match=r"x must have shape \(B, 4\), got \(4, 3\)"):
        model(x[:, :3], z)
    with pytest.raises(ValueError, match=r"z must have shape \(B, 5\) or \(2, B, 5\) with B=4"):
        model(x, z[:3])
    with pytest.raises(TypeError, match="z must have the model's dtype torch.float64"):
        model(x, z.float())
    with pytest.raises(ValueError, match=r"z_lower must have shape \(B, 5\)"):
        model(x, z, z_lower=z[:2])
    with pytest.raises(ValueError, match=r"lower must be one of \('shared', 'per_head'\)"):
        ABNet(robot_hocbf, 5, lower="each")
    with pytest.raises(ValueError, match=r"penalty must be one of \('sigmoid', 'softplus'\)"):
        ABNet(robot_hocbf, 5, penalty="relu")
    with pytest.raises(ValueError, match="penalty_scale must be a positive number"):
        ABNet(robot_hocbf, 5, penalty_scale=0.0)
    with pytest.raises(ValueError, match="heads must be a positive int, got 0"):
        ABNet(robot_hocbf, 5, heads=0)
    with pytest.raises(TypeError, match=r"hocbf must be an abnet.cbf.HOCBF"):
        ABNet(object(), 5)


def test_reference_tensor_replaces_network_reference(robot_hocbf_bounded, make_states):
    hocbf = robot_hocbf_bounded
    model = scramble(ABNet(hocbf, 5, hidden=(16, 8), heads=3, dtype=DT), seed=71)
    x, z = make_states(10, seed=72), observations(10, seed=73)
    ref = 3.0 * torch.randn(10, 2, dtype=DT, generator=torch.Generator().manual_seed(74))
    _, plain = model(x, z, return_info=True)
    u, info = model(x, z, reference=ref, return_info=True)
    # the raw outputs are the network's, the QP reference is the given one
    torch.testing.assert_close(info.outputs, model.trunk(z)[..., :2], rtol=0, atol=0)
    torch.testing.assert_close(info.outputs, plain.u_ref, rtol=0, atol=0)
    torch.testing.assert_close(info.u_ref, ref.expand(3, 10, 2), rtol=0, atol=0)
    assert not torch.allclose(info.u_heads, plain.u_heads)
    A, b = hocbf.rows(hocbf.terms(x, info.lower), info.top)
    active = 0
    for k in range(3):
        for i in range(10):
            if not bool(info.qp.feasible[k, i]):
                continue
            r = ref[i].numpy()
            sol = quadprog_solve(np.eye(2), -r, A[i].detach().numpy(), b[k, i].detach().numpy())
            np.testing.assert_allclose(info.u_heads[k, i].detach().numpy(), sol, atol=1e-8)
            active += int(not np.allclose(sol, r, atol=1e-6))
    assert active >= 3
    # per-head reference (h, B, q)
    per_head = torch.stack([ref, -ref, 0.5 * ref])
    _, info_h = model(x, z, reference=per_head, return_info=True)
    torch.testing.assert_close(info_h.u_ref, per_head, rtol=0, atol=0)
    torch.testing.assert_close(info_h.u_heads[0], info.u_heads[0], rtol=0, atol=1e-12)
    # teacher forcing: the fused control's gradient does not reach the reference outputs
    model.zero_grad()
    u.square().sum().backward()
    # last layer columns: [u_ref (q = 2) | raw p_m (J = 1)]
    for g in (model.trunk.weights[-1].grad, model.trunk.biases[-1].grad):
        assert g[..., :2].abs().max() == 0 and g[..., 2:].abs().max() > 0


def test_reference_callable_and_none(robot_hocbf, make_states):
    torch.manual_seed(81)
    model = ABNet(robot_hocbf, 5, hidden=(8,), heads=2, dtype=DT)
    x, z = make_states(6, seed=82), observations(6, seed=83)
    u0, info0 = model(x, z, return_info=True)
    torch.testing.assert_close(info0.outputs, info0.u_ref, rtol=0, atol=0)
    u1, info1 = model(x, z, reference=lambda o: 2.0 * o + 1.0, return_info=True)
    torch.testing.assert_close(info1.outputs, info0.u_ref, rtol=0, atol=0)
    torch.testing.assert_close(info1.u_ref, 2.0 * info0.u_ref + 1.0, rtol=0, atol=0)
    # the identity callable is the default reference
    u2 = model(x, z, reference=lambda o: o)
    torch.testing.assert_close(u2, u0, rtol=0, atol=0)
    assert not torch.allclose(u1, u0)


def test_reference_errors(robot_hocbf, make_states):
    model = ABNet(robot_hocbf, 5, hidden=(8,), heads=2, dtype=DT)
    x, z = make_states(4, seed=1), observations(4, seed=2)
    with pytest.raises(ValueError, match=r"reference must have shape \(4, 2\) or \(2, 4, 2\)"):
        model(x, z, reference=torch.zeros(3, 2, dtype=DT))
    with pytest.raises(ValueError, match=r"shape \(2, 4, 2\) from the callable"):
        model(x, z, reference=lambda o: o[0])
    with pytest.raises(TypeError, match="reference must have the model's dtype torch.float64"):
        model(x, z, reference=torch.zeros(4, 2))
    with pytest.raises(TypeError, match="reference must be None, a torch.Tensor or a callable"):
        model(x, z, reference=[[0.0, 0.0]] * 4)
    with pytest.raises(TypeError, match="reference callable must return a torch.Tensor"):
        model(x, z, reference=lambda o: 0.0)


def test_detach_penalties_second_pass_draws_the_same_dropout_mask(robot_hocbf_bounded,
                                                                   make_states):
    plain = ABNet(robot_hocbf_bounded, 5, hidden=(16, 8), heads=3, dropout=0.5, dtype=DT)
    detached = ABNet(robot_hocbf_bounded, 5, hidden=(16, 8), heads=3, dropout=0.5,
                     detach_penalties=True, dtype=DT)
    detached.load_state_dict(plain.state_dict())
    plain.train()
    detached.train()
    x = make_states(32, seed=75)
    z = observations(32, seed=76).requires_grad_()
    torch.manual_seed(5)
    u_a, info_a = plain(x, z, return_info=True)
    after_a = torch.rand(4)
    torch.manual_seed(5)
    u_b, info_b = detached(x, z, return_info=True)
    after_b = torch.rand(4)
    # the penalties come from the same mask as the outputs, as in one pass
    torch.testing.assert_close(info_b.top, info_a.top, rtol=0, atol=0)
    torch.testing.assert_close(u_b, u_a, rtol=0, atol=0)
    # and the random stream goes on from where one pass leaves it
    torch.testing.assert_close(after_b, after_a, rtol=0, atol=0)
    # dropout is active: another draw gives other penalties
    _, info_c = detached(x, z, return_info=True)
    assert not torch.equal(info_c.top, info_b.top)


def test_detach_penalties_stops_their_gradient_at_z(robot_hocbf_bounded, make_states):
    torch.manual_seed(0)
    plain = scramble(ABNet(robot_hocbf_bounded, 5, hidden=(16, 8), heads=3, dtype=DT),
                     seed=71, scale=2.0)
    detached = ABNet(robot_hocbf_bounded, 5, hidden=(16, 8), heads=3, detach_penalties=True,
                     dtype=DT)
    detached.load_state_dict(plain.state_dict())
    x = make_states(32, seed=72)
    target = torch.randn(32, 2, dtype=DT, generator=torch.Generator().manual_seed(73))
    z_a = observations(32, seed=74).requires_grad_()
    z_b = z_a.detach().clone().requires_grad_()
    u_a, info_a = plain(x, z_a, return_info=True)
    u_b, info_b = detached(x, z_b, return_info=True)
    torch.testing.assert_close(u_b, u_a, rtol=0, atol=0)
    torch.testing.assert_close(info_b.top, info_a.top, rtol=0, atol=0)
    info_a.top.retain_grad()
    (u_a - target).square().sum().backward()
    (u_b - target).square().sum().backward()
    assert info_a.top.grad.abs().sum() > 0  # the penalties matter to this loss
    # the parameters get the same gradient (the heads' MLPs still learn the penalties)
    for (name, p_a), p_b in zip(plain.named_parameters(), detached.parameters(), strict=True):
        torch.testing.assert_close(p_b.grad, p_a.grad, rtol=1e-10, atol=1e-12, msg=name)
    # z's gradient lacks exactly the penalties' part: dL/dtop . dtop/dz of the plain model
    z_c = z_a.detach().clone().requires_grad_()
    top_c = plain._penalty_map(plain.trunk(z_c)[..., 2:3])
    (through_top,) = torch.autograd.grad(top_c, z_c, grad_outputs=info_a.top.grad)
    assert through_top.abs().sum() > 0
    torch.testing.assert_close(z_b.grad, z_a.grad - through_top, rtol=1e-10, atol=1e-12)
    # an observation that needs no gradient costs no second MLP pass
    calls = []
    hook = detached.trunk.register_forward_hook(lambda *_: calls.append(1))
    detached(x, z_b.detach())
    detached(x, z_b)
    hook.remove()
    assert len(calls) == 3
    with pytest.raises(TypeError, match="detach_penalties must be a bool"):
        ABNet(robot_hocbf_bounded, 5, detach_penalties=1)
