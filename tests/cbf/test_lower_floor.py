"""lower_penalty_floor against closed forms on integrator chains driving towards a wall.

Wall b = D - p. Double integrator x = (p, v): ψ_1 = -v + p_1 s with s = D - p, so the
smallest p_1 with ψ_1 >= 0 at every state is max(0, max v / s). Triple integrator
x = (p, v, a): ψ_2 = ψ̇_1 + p_2 ψ_1 = -a - p_1 v + p_2 (-v + p_1 s), so given p_1 the
smallest p_2 is max(0, max (a + p_1 v) / (p_1 s - v)) over states with p_1 s - v > 0.
"""

from __future__ import annotations

import pytest
import torch

from abnet.cbf import HOCBF, ControlAffineSystem, SafetyConstraint, lower_penalty_floor

D = 10.0
F64 = torch.float64


def _chain(n: int) -> ControlAffineSystem:
    """n-th order integrator: x_i' = x_{i+1}, x_n' = u."""

    def f(x):
        return torch.cat([x[..., 1:], torch.zeros_like(x[..., :1])], -1)

    def g(x):
        col = torch.zeros(n, 1, dtype=x.dtype)
        col[-1, 0] = 1.0
        return col.expand(*x.shape[:-1], n, 1)

    return ControlAffineSystem(f, g, state_dim=n, control_dim=1)


def _wall(n: int, extra: list[SafetyConstraint] | None = None) -> HOCBF:
    cons = [SafetyConstraint(lambda x: D - x[..., 0], name="wall"), *(extra or [])]
    return HOCBF(_chain(n), cons)


def _states(count: int, n: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    lo = torch.tensor([-2.0, -4.0, -3.0][:n], dtype=F64)
    hi = torch.tensor([9.5, 6.0, 3.0][:n], dtype=F64)
    return lo + (hi - lo) * torch.rand(count, n, generator=gen, dtype=F64)


def test_double_integrator_matches_closed_form_and_is_tight():
    hocbf = _wall(2)
    x = _states(2000, 2, seed=0)
    floor = lower_penalty_floor(hocbf, x)
    expected = (x[:, 1] / (D - x[:, 0])).amax().clamp(min=0.0)
    assert floor.shape == (1, 1) and floor.dtype == F64
    torch.testing.assert_close(floor[0, 0], expected, rtol=1e-12, atol=1e-12)
    psi1 = hocbf.terms(x, floor.expand(2000, 1, 1)).psi_all[:, 0, 1]
    assert psi1.min() >= -1e-12  # every state inside C_1 at the floor
    below = hocbf.terms(x, (0.99 * floor).expand(2000, 1, 1)).psi_all[:, 0, 1]
    assert below.min() < 0  # and the floor is the smallest such penalty


def test_states_already_inside_need_no_penalty():
    x = torch.tensor([[0.0, -1.0], [5.0, -0.5]], dtype=F64)  # moving away from the wall
    assert lower_penalty_floor(_wall(2), x).tolist() == [[0.0]]


def test_third_order_floors_follow_order_by_order():
    hocbf = _wall(3)
    x = _states(2000, 3, seed=1)
    s, v = D - x[:, 0], x[:, 1]
    # The state that sets p_1 lies on the boundary of C_1 at the floor; it must move inward
    # there (psi_1' = -a - p_1 v > 0) or no p_2 exists (the next test).
    worst = int((v / s).argmax())
    x[worst, 2] = -(v / s)[worst] * v[worst] - 1.0
    floor = lower_penalty_floor(hocbf, x)
    a = x[:, 2]
    p1 = (v / s).amax().clamp(min=0.0)
    psi1 = p1 * s - v
    pos = psi1 > 0
    p2 = ((a + p1 * v)[pos] / psi1[pos]).amax().clamp(min=0.0)
    assert floor.shape == (1, 2)
    torch.testing.assert_close(floor[0], torch.stack([p1, p2]), rtol=1e-9, atol=1e-9)
    psi = hocbf.terms(x, floor.expand(2000, 1, 2)).psi_all[:, 0]
    assert psi[:, 1].min() >= -1e-9 and psi[:, 2].min() >= -1e-9


def test_mixed_degrees_give_zero_for_orders_a_constraint_lacks():
    speed = SafetyConstraint(lambda x: 5.0 - x[..., 1], name="speed")  # degree 1
    hocbf = _wall(2, [speed])
    x = torch.tensor([[0.0, 2.0], [8.0, 1.0]], dtype=F64)
    floor = lower_penalty_floor(hocbf, x)
    assert floor.shape == (2, 1)
    torch.testing.assert_close(floor, torch.tensor([[0.5], [0.0]], dtype=F64))


def test_float32_states_are_promoted():
    x = torch.tensor([[0.0, 4.0]], dtype=torch.float32)
    assert lower_penalty_floor(_wall(2), x).tolist() == [[0.4]]


@pytest.mark.parametrize(
    ("x", "match"),
    [
        (torch.tensor([[11.0, 0.0], [0.0, 1.0]], dtype=F64), r"1 of 2 do not \(first: row 0\)"),
        (torch.tensor([[0.0, 1.0], [10.0, 1.0]], dtype=F64), r"boundary.*first: row 1"),
        # third order: the p_1 state sits on the boundary of C_1 moving out (a > -p_1 v)
        (torch.tensor([[0.0, 1.0, 0.0]], dtype=F64), r"boundary.*no constant p_2"),
    ],
)
def test_states_no_penalty_can_reach_are_named(x, match):
    with pytest.raises(ValueError, match=match):
        lower_penalty_floor(_wall(x.shape[1]), x)


def test_bad_input():
    hocbf = _wall(2)
    with pytest.raises(TypeError, match="hocbf must be an abnet.cbf.HOCBF"):
        lower_penalty_floor("hocbf", torch.zeros(1, 2, dtype=F64))
    with pytest.raises(TypeError, match="states must be a floating-point tensor"):
        lower_penalty_floor(hocbf, torch.zeros(1, 2, dtype=torch.long))
    with pytest.raises(ValueError, match=r"states must have shape \(N, 2\)"):
        lower_penalty_floor(hocbf, torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match="finite"):
        lower_penalty_floor(hocbf, torch.tensor([[float("nan"), 0.0]], dtype=F64))
    first_order = HOCBF(_chain(1), SafetyConstraint(lambda x: D - x[..., 0]))
    with pytest.raises(ValueError, match="relative degree >= 2"):
        lower_penalty_floor(first_order, torch.zeros(1, 1, dtype=F64))
