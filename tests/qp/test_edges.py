"""``solve_qp`` at the edges of float64: ill-conditioned ``H`` and entries from 1e-300 to 1e308.

Every answer reported feasible must be feasible and optimal, at any conditioning and magnitude;
what cannot be solved in float64 must be refused (``ValueError`` naming ``H``) or flagged
infeasible. The references are independent of ``abnet.qp``: quadprog on the well-scaled problem
a sample was built from (the same minimiser, scaled by powers of two) where its conditioning is
moderate, else the exact solution of the same float64 data (mpmath, ``qp_problems.exact_solve``).
Both the compiled ``q <= 2`` path and the tensor code are checked (``ABNET_NATIVE``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from qp_problems import exact_objective, exact_solve

from abnet import InfeasibleQPError
from abnet.qp import solve_qp

f64 = torch.float64
NATIVE = pytest.mark.parametrize("native", ["1", "0"])


def t(x):
    return torch.tensor(x, dtype=f64)


def _objective(H, F, u):
    return 0.5 * float(u @ H @ u) + float(F @ u)


@NATIVE
def test_nearly_singular_hessian_is_solved(native, monkeypatch):
    # cond(H) = 1e16: the closed forms through H⁻¹ cancel to u = (0, 0) with objective 0
    monkeypatch.setenv("ABNET_NATIVE", native)
    H, F, A, b = torch.diag(t([1.0, 1e-16])), t([-2.0, -2.0]), t([[1.0, 1.0]]), t([1.0])
    u, info = solve_qp(H, F, A, b, return_info=True)
    assert bool(info.feasible)
    assert float(A[0] @ u) <= 1 + 1e-12
    # optimum: u ≈ (1e-16, 1), objective ≈ -2 (u_1 = 1e-16 u_2, u_1 + u_2 = 1)
    assert _objective(H, F, u) == pytest.approx(-2.0, rel=1e-9)


@NATIVE
def test_rows_near_the_float64_limit_are_rescaled_without_overflow(native, monkeypatch):
    monkeypatch.setenv("ABNET_NATIVE", native)
    F = t([-2.0, -2.0])
    u, info = solve_qp(None, F, t([[9e307, 9e307]]), t([9e307]), return_info=True)
    assert bool(info.feasible)
    torch.testing.assert_close(u, t([0.5, 0.5]), rtol=1e-12, atol=0)
    # a bound of 1.7e308 on a unit row is inactive: the unconstrained optimum
    u, info = solve_qp(None, F, t([[1.0, 1.0]]), t([1.7e308]), return_info=True)
    assert bool(info.feasible)
    torch.testing.assert_close(u, t([2.0, 2.0]), rtol=1e-12, atol=0)


@NATIVE
def test_infeasible_rows_near_the_float64_limit_are_flagged(native, monkeypatch):
    # u_1 <= -1 and u_1 >= 1, every entry times 1.7e308
    monkeypatch.setenv("ABNET_NATIVE", native)
    big = 1.7e308
    F, A, b = t([-2.0, -2.0]), t([[big, 0.0], [-big, 0.0]]), t([-big, -big])
    _, info = solve_qp(None, F, A, b, return_info=True)
    assert not bool(info.feasible)
    with pytest.raises(InfeasibleQPError):
        solve_qp(None, F, A, b, on_infeasible="raise")




# Property test: deterministic samples over conditioning 1e0-1e18 and magnitudes 1e-300-1e308.

SAMPLES = 240
# quadprog (a dual active-set method with a Cholesky factor) is the reference where H's
# condition number is at most this; beyond it, the exact solution of the same float64 data.
QUADPROG_MAX_COND = 1e6
# Below this condition number (of diag(H)^-1/2 H diag(H)^-1/2) a feasible QP must be solved,
# not refused: solve_qp refuses above an estimate of 1e14.
MUST_SOLVE_COND = 1e10
# "optimal": the objective at most this far above the optimum, relative to |obj| + |F| |u|
OBJECTIVE_TOL = 1e-8


def _normal_range(lo: float, hi: float) -> tuple[int, int]:
    """Powers ``e`` with ``2^e lo`` and ``2^e hi`` normal floats (``lo <= hi``, log2 units)."""
    return math.ceil(-1021 - lo), math.floor(1022 - hi)


def _both(r1: tuple[int, int], r2: tuple[int, int]) -> tuple[int, int]:
    """The intersection of two ranges of exponents."""
    return max(r1[0], r2[0]), min(r1[1], r2[1])


def _log2_range(x: np.ndarray) -> tuple[float, float]:
    """``(log2 min|x|, log2 max|x|)`` over the nonzero entries of ``x``."""
    nz = np.abs(x[x != 0])
    return float(np.log2(nz.min())), float(np.log2(nz.max()))


def _edge_sample(i: int):
    """Sample ``i``: a QP in ``v`` (well scaled, condition 10^[0, 18]) and the same QP in
    ``u = 2^e_u v`` with the objective times ``2^e_H`` and row ``j`` times ``2^e_j``.

    Powers of two scale exactly, so both have the same minimiser (``u = 2^e_u v``); every
    exponent is drawn where every nonzero entry of the scaled problem stays a normal float.
    Rows of samples 0, 10, 20, ... reach the largest floats, of 5, 15, ... the smallest.
    One sample in five (``m >= 2``) is made infeasible: its last row is the negation of the
    one before, shifted by -1.
    """
    rng = np.random.default_rng(1000 + i)
    q, m = int(rng.integers(1, 4)), int(rng.choice([1, 2, 4]))
    log_cond = float(rng.uniform(0, 18))
    eig = 10.0 ** rng.uniform(-log_cond, 0, q)
    eig[0] = 1.0
    if q > 1:
        eig[1] = 10.0**-log_cond
    diagonal = rng.random() < 0.3
    Q = np.eye(q) if diagonal else np.linalg.qr(rng.standard_normal((q, q)))[0]
    H = (Q * eig) @ Q.T
    H = 0.5 * (H + H.T)
    A = rng.standard_normal((m, q))
    b = A @ rng.standard_normal(q) + rng.random(m)
    F = -H @ (3 * rng.standard_normal(q))
    infeasible = m >= 2 and rng.random() < 0.2
    if infeasible:
        A[-1], b[-1] = -A[-2], -b[-2] - 1.0
    # exponents: e_u first, then e_H (H and F) and each e_j (a_j and b_j) in their ranges
    (h_lo, h_hi), (f_lo, f_hi) = _log2_range(H), _log2_range(F) if F.any() else (0.0, 0.0)
    e_u = int(rng.integers(-1000, 1001))
    lo, hi = _both(_normal_range(h_lo - 2 * e_u, h_hi - 2 * e_u),
                   _normal_range(f_lo - e_u, f_hi - e_u))
    if lo > hi:  # no room for this e_u: the variables unscaled
        e_u = 0
        lo, hi = _both(_normal_range(h_lo, h_hi), _normal_range(f_lo, f_hi))
    e_H = int(rng.integers(lo, hi + 1))
    e_rows = []
    for j in range(m):
        a_lo, a_hi = _log2_range(A[j])
        b_lo, b_hi = _log2_range(b[j : j + 1]) if b[j] else (0.0, 0.0)
        r_lo, r_hi = _both(_normal_range(a_lo, a_hi), _normal_range(b_lo + e_u, b_hi + e_u))
        pinned = {0: r_hi, 5: r_lo}.get(i % 10)  # some rows at the ends of the range
        e_rows.append(int(rng.integers(r_lo, r_hi + 1)) if pinned is None else pinned)
    e_r = np.array(e_rows)
    H_s = np.ldexp(H, e_H - 2 * e_u)
    F_s = np.ldexp(F, e_H - e_u)
    A_s = np.ldexp(A, e_r[:, None])
    b_s = np.ldexp(b, e_r + e_u)
    for x, x_s, e in ((H, H_s, e_H - 2 * e_u), (F, F_s, e_H - e_u),
                      (A, A_s, e_r[:, None]), (b, b_s, e_r + e_u)):
        assert np.array_equal(np.ldexp(x_s, -np.asarray(e)), x)  # exact
    base, scaled = (H, F, A, b), tuple(torch.from_numpy(x) for x in (H_s, F_s, A_s, b_s))
    return base, scaled, e_u, infeasible, (q, m, log_cond, diagonal)


def test_feasible_answers_are_right_at_any_conditioning_and_magnitude(monkeypatch):
    """Samples of :func:`_edge_sample`: a feasible QP of condition at most 1e10 is reported
    feasible; anything reported feasible meets its rows within the documented tolerance
    (``FEASIBLE_TOL``, relative per row) and is optimal to ``OBJECTIVE_TOL``; an ``H`` that is
    not positive definite in exact arithmetic (condition ~1e16 and above rounds to indefinite)
    is refused or flagged. A sample counts once, by its first failure."""
    import quadprog

    failures, seen = [], {"quadprog": 0, "exact": 0, "refused": 0, "flagged": 0,
                          "above 1e10 solved": 0, "infeasible": 0}
    extremes = [math.inf, -math.inf]  # smallest and largest nonzero |entry| solved feasible
    for i in range(SAMPLES):
        (H, F, A, b), scaled, e_u, infeasible, desc = _edge_sample(i)
        monkeypatch.setenv("ABNET_NATIVE", "1" if i % 2 else "0")
        ex = None
        try:
            u, info = solve_qp(*scaled, return_info=True)
        except ValueError as err:
            assert "H must be" in str(err), (i, desc, err)
            seen["refused"] += 1
            ex = exact_solve(H, F, A, b)
            if ex["spd"] and ex["cond"] <= MUST_SOLVE_COND:
                failures.append((i, desc, f"refused at condition {float(ex['cond']):.1e}"))
            continue
        cond = float(np.linalg.cond(H))
        trust_quadprog = not infeasible and cond <= QUADPROG_MAX_COND
        if not trust_quadprog:
            ex = exact_solve(H, F, A, b)
        if not bool(info.feasible):
            seen["flagged" if not infeasible else "infeasible"] += 1
            must = not infeasible and (trust_quadprog or (
                ex["spd"] and ex["feasible"] and ex["cond"] <= MUST_SOLVE_COND))
            if must:
                failures.append((i, desc, "feasible QP flagged infeasible"))
            continue
        if infeasible or (ex is not None and not (ex["spd"] and ex["feasible"])):
            failures.append((i, desc, "reported feasible: H indefinite or QP infeasible"))
            continue
        v = np.ldexp(u.numpy(), -e_u)  # in the units of the well-scaled problem (exact)
        if trust_quadprog:
            seen["quadprog"] += 1
            ref = quadprog.solve_qp(H, -F, -A.T, -b)[0]
            v0 = np.linalg.solve(H, -F)
        else:
            seen["exact"] += 1
            ref, v0 = (np.array([float(x) for x in ex[k]]) for k in ("u", "u0"))
            if ex["cond"] > MUST_SOLVE_COND:
                seen["above 1e10 solved"] += 1
        nz = np.abs(np.concatenate([x.numpy().ravel() for x in scaled]))
        extremes = [min(extremes[0], nz[nz > 0].min()), max(extremes[1], nz.max())]
        scale = np.abs(b) + np.linalg.norm(A, axis=1) * (np.linalg.norm(v) + np.linalg.norm(v0))
        if not np.all(A @ v - b <= 1e-7 * scale):
            failures.append((i, desc, f"rows violated by {np.max((A @ v - b) / scale):.1e}"))
            continue
        o, o_ref = (float(exact_objective(H, F, x)) for x in (v, ref))
        gap = (o - o_ref) / (abs(o_ref) + float(np.abs(F) @ np.abs(ref)))
        if gap > OBJECTIVE_TOL:
            failures.append((i, desc, f"objective above the optimum by {gap:.1e} (relative)"))
    assert not failures, failures
    # the samples reach what the test is about
    assert seen["quadprog"] >= 40 and seen["exact"] >= 40, seen
    assert seen["refused"] >= 10 and seen["above 1e10 solved"] >= 5, seen
    assert seen["infeasible"] >= 10, seen
    assert extremes[0] < 1e-300 and extremes[1] > 1e307, extremes


def _switched_sample(seed: int):
    """A QP (``q`` 2 or 3) whose ``H`` has condition 2e10 to 1e11: over the explicit method's
    switch (estimate ``max|H| max|H⁻¹| > 1e10``), so ``solve_qp`` solves it by the interior
    point."""
    rng = np.random.default_rng(seed)
    q, m = int(rng.integers(2, 4)), int(rng.choice([1, 2, 4]))
    cond = 10 ** rng.uniform(10.3, 11)
    eig = 10.0 ** rng.uniform(-math.log10(cond), 0, q)
    eig[0], eig[1] = 1.0, 1 / cond
    Q = np.linalg.qr(rng.standard_normal((q, q)))[0]
    H = (Q * eig) @ Q.T
    H = 0.5 * (H + H.T)
    A = rng.standard_normal((m, q))
    b = A @ rng.standard_normal(q) + rng.random(m)
    F = -H @ (3 * rng.standard_normal(q))
    return H, F, A, b, rng


@pytest.mark.parametrize("seed", range(12))
def test_gradients_where_the_general_method_takes_over(seed):
    """Autograd's Jacobian of ``u`` against central differences, along one direction per
    argument: ``H R H`` (``R`` symmetric) for ``H`` and ``H r`` for ``F`` (so the change of ``u``
    is of the size of the step despite the conditioning), random for ``A`` and ``b``. The step
    moves ``u`` by about 1e-3 (|u| + 1) and keeps the active set (``u`` is smooth there); the
    difference of the predicted and the actual change of ``u`` must be below 1e-2 of it
    (round-off of ``u`` at condition 1e11 is ~1e-5 relative)."""
    H, F, A, b, rng = _switched_sample(seed)
    assert np.abs(H).max() * np.abs(np.linalg.inv(H)).max() > 1e10  # switched
    q = len(F)
    xs = [torch.tensor(x, requires_grad=True) for x in (H, F, A, b)]
    u, info = solve_qp(*xs, return_info=True)
    assert bool(info.feasible)
    rows = [torch.autograd.grad(u[i], xs, retain_graph=True) for i in range(q)]
    R = rng.standard_normal((q, q))
    directions = [H @ (R + R.T) @ H, H @ rng.standard_normal(q),
                  rng.standard_normal(A.shape), rng.standard_normal(b.shape)]
    size = 1e-3 * (float(u.detach().norm()) + 1)
    base = [x.detach() for x in xs]
    for k, d in enumerate(directions):
        d = torch.from_numpy(d)
        predicted = torch.stack([(row[k] * d).sum() for row in rows])  # J d, (q,)
        step = min(size / max(float(predicted.norm()), 1e-300), 1e-3 / float(d.abs().max()))

        def at(sign, k=k, d=d, step=step):
            args = list(base)
            args[k] = base[k] + sign * step * d
            return solve_qp(*args, return_info=True)

        for _ in range(20):  # halve the step until both sides keep H definite, the active set
            try:
                (u_p, i_p), (u_m, i_m) = at(1.0, step=step), at(-1.0, step=step)
            except ValueError:
                step /= 2
                continue
            if torch.equal(i_p.active, i_m.active) and torch.equal(i_p.active, info.active):
                break
            step /= 2
        else:
            pytest.fail(f"no step keeps the active set for argument {'HFAb'[k]}")
        change = (u_p - u_m) / 2
        err = float((change - step * predicted).norm())
        assert err <= 1e-2 * max(float(change.norm()), float(step * predicted.norm()), size), (
            "HFAb"[k], err, float(change.norm()))
