"""check_feasibility on a double integrator braking before a wall, where the answer is known.

x = (position p, velocity v), u = acceleration in [-a, a], wall b = d - p (degree 2), linear
class-K with penalties p_1, p_2. With s = d - p:

    ψ_0 = s,  ψ_1 = ḃ + p_1 b = -v + p_1 s,
    HOCBF:    ψ̇_1 + p_2 ψ_1 = -u - p_1 v + p_2 (-v + p_1 s) >= 0
              <=>  u <= p_1 p_2 s - (p_1 + p_2) v.

With u >= -a the QP is feasible iff g := (p_1 + p_2) v - p_1 p_2 s - a <= 0 (the braking
physics v² > 2 a s appears, for linear class-K, as this straight line). Inside the safe set
(s >= 0, v <= p_1 s) infeasible states exist iff p_1² s > a, i.e. beyond s = a / p_1². The
least-violation control splits the gap g between the two conflicting rows, so its violation
grows with g.
"""

from __future__ import annotations

import pytest
import torch

from abnet.cbf import HOCBF, ControlAffineSystem, SafetyConstraint, check_feasibility

D, A_MAX, P1, P2 = 10.0, 2.0, 1.0, 2.0


def _wall(u_bounds: bool = True) -> HOCBF:
    system = ControlAffineSystem(
        lambda x: torch.stack([x[..., 1], torch.zeros_like(x[..., 0])], -1),
        lambda x: torch.tensor([[0.0], [1.0]], dtype=x.dtype).expand(*x.shape[:-1], 2, 1),
        state_dim=2, control_dim=1,
    )
    kw = {"u_min": -A_MAX, "u_max": A_MAX} if u_bounds else {}
    return HOCBF(system, SafetyConstraint(lambda x: D - x[..., 0], name="wall"), **kw)


def _box(count: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    lo = torch.tensor([-2.0, -4.0], dtype=torch.float64)
    hi = torch.tensor([12.0, 16.0], dtype=torch.float64)
    return lo + (hi - lo) * torch.rand(count, 2, generator=gen, dtype=torch.float64)


def test_matches_the_hand_derived_region():
    x = _box(2000, seed=0)
    frac, info = check_feasibility(_wall(), x, lower=P1, top=P2, worst=5)
    s, v = D - x[:, 0], x[:, 1]
    gap = (P1 + P2) * v - P1 * P2 * s - A_MAX
    inside = (s >= 0) & (v <= P1 * s)
    clear = gap.abs() > 1e-6  # away from the boundary line, where round-off may decide
    assert torch.equal(info.inside, inside)
    assert torch.equal(info.feasible[clear], (gap <= 0)[clear])
    bad = inside & (gap > 0)
    assert int(bad.sum()) > 100 and int((inside & (gap <= 0)).sum()) > 100  # both occur
    assert info.num_inside == int(inside.sum()) and info.num_infeasible == int(bad.sum())
    assert frac.item() == pytest.approx(int(bad.sum()) / int(inside.sum()), abs=1e-3)
    # infeasible inside states lie beyond s = a / p_1^2 only
    assert float(s[bad].min()) > A_MAX / P1**2
    # the least violation grows with the gap; the worst states are those of largest gap
    order = torch.argsort(gap[bad], descending=True)
    torch.testing.assert_close(info.worst, x[bad][order[:5]], rtol=0, atol=0)
    assert bool((info.worst_violation[:-1] >= info.worst_violation[1:]).all())
    torch.testing.assert_close(info.worst_violation, gap[bad][order[:5]] / 2, rtol=1e-3,
                               atol=1e-6)
    assert bool((info.violation[info.feasible] == 0).all())


def test_fraction_over_the_box_equals_the_polygon_area():
    # on a grid of spacing h the fraction is area(bad) / area(inside) + O(h) (0.002 at h = 0.1)
    # box s in [0, 8], v in [0, 8]; inside: v <= s; bad: v > (a + p1 p2 s) / (p1 + p2)
    n = 81
    s = torch.linspace(0.0, 8.0, n, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(s, s, indexing="ij"), -1).reshape(-1, 2)
    x = torch.stack([D - grid[:, 0], grid[:, 1]], -1)
    frac, _ = check_feasibility(_wall(), x, lower=P1, top=P2)
    # bad: between v = (2 + 2 s) / 3 and v = s, which meet at s = 2: ∫_2^8 (s - 2) / 3 ds = 6
    area_bad = 6.0**2 / 2 / 3
    area_inside = 8.0**2 / 2
    assert frac.item() == pytest.approx(area_bad / area_inside, abs=0.01)


def test_without_bounds_inside_is_always_feasible():
    frac, info = check_feasibility(_wall(u_bounds=False), _box(500, seed=1), lower=P1, top=P2)
    assert frac.item() == 0.0 and bool(info.feasible.all()) and info.worst.shape == (0, 2)


def test_no_state_inside_gives_nan_and_float32_states():
    x = torch.tensor([[D + 1.0, 0.0], [D + 2.0, 1.0]])  # behind the wall, float32
    frac, info = check_feasibility(_wall(), x, lower=P1, top=P2)
    assert torch.isnan(frac) and info.num_inside == 0 and info.inside.dtype == torch.bool
    assert info.violation.dtype == torch.float64
