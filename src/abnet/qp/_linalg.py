"""Small batched linear algebra in closed form.

Batched LAPACK calls on CPU cost microseconds *per matrix* for 2x2 systems (cholesky and solve
loop over the batch), which dominates CBF-QP layers. For sizes ``<= 3`` these helpers use
closed forms built from elementwise tensor ops (fast, and differentiable by autograd); larger
sizes fall back to ``torch.linalg``.
"""

from __future__ import annotations

import torch


def sum_last(x: torch.Tensor) -> torch.Tensor:
    """Sum over the last dimension; unrolled for sizes <= 4, where CPU reductions are slow."""
    if 0 < x.shape[-1] <= 4:
        parts = x.unbind(-1)
        out = parts[0]
        for part in parts[1:]:
            out = out + part
        return out
    return x.sum(-1)


def norm(x: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over the last dimension (cheaper than ``vector_norm`` for tiny sizes)."""
    return sum_last(x * x).sqrt()


def _ldl_inverse_3x3(H: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse ``(..., 3, 3)`` of symmetric ``H`` from its ``LDLᵀ`` factors, and ``D > 0``.

    The factorisation without pivoting is backward stable for positive definite ``H``, so the
    inverse is accurate to ``cond(H) · eps``; the adjugate's 2x2 minors cancel to
    ``cond(H)² · eps`` when two eigenvalues are small (measured: the explicit method's ``u``
    off by 3e-1 relatively at condition 1e9, 4e-8 with this inverse).
    """
    h00, h10, h11 = H[..., 0, 0], H[..., 1, 0], H[..., 1, 1]
    h20, h21, h22 = H[..., 2, 0], H[..., 2, 1], H[..., 2, 2]
    l10, l20 = h10 / h00, h20 / h00
    d1 = h11 - l10 * h10
    e21 = h21 - l20 * h10  # d1 * l21
    l21 = e21 / d1
    d2 = h22 - l20 * h20 - l21 * e21
    # L⁻¹ = [[1, 0, 0], [x10, 1, 0], [x20, x21, 1]]; H⁻¹ = L⁻ᵀ D⁻¹ L⁻¹
    x10, x21, x20 = -l10, -l21, l10 * l21 - l20
    i0, i1, i2 = 1 / h00, 1 / d1, 1 / d2
    c02, c12 = x20 * i2, x21 * i2
    c01 = x10 * i1 + x20 * c12
    c00 = i0 + x10 * x10 * i1 + x20 * c02
    c11 = i1 + x21 * c12
    inv = torch.stack((c00, c01, c02, c01, c11, c12, c02, c12, i2), -1).view(H.shape)
    return inv, (h00 > 0) & (d1 > 0) & (d2 > 0)


def dot(x: torch.Tensor, y: torch.Tensor, dim: int) -> torch.Tensor:
    """``(x * y).sum(dim)`` (broadcasting), unrolled: short non-inner reductions are slow.

    ``dim`` indexes the broadcast shape; both tensors must have that dimension.
    """
    dim = dim - max(x.dim(), y.dim()) if dim >= 0 else dim
    if x.shape[dim] == 0 or y.shape[dim] == 0:
        return (x * y).sum(dim)
    xs, ys = x.unbind(dim), y.unbind(dim)
    out = xs[0] * ys[0]
    for xp, yp in zip(xs[1:], ys[1:], strict=True):
        out.addcmul_(xp, yp)
    return out


def solve_leading(M: torch.Tensor, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve ``M x = r`` for small systems indexed by the *leading* dimensions.

    The batch sits in the trailing dimensions, so the closed forms (Cramer's rule, ``k <= 3``)
    are elementwise ops over contiguous batch rows; larger ``k`` falls back to
    ``torch.linalg.solve_ex``.

    Args:
        M: ``(k, k, ...)`` with positive diagonal (Gram matrices).
        r: ``(k, ...)``.

    Returns:
        ``(x (k, ...), ratio (...))`` with the Hadamard ratio ``det(M) / prod(diag(M))`` (in
        ``[0, 1]`` for positive semidefinite ``M``; 0 when singular). Entries with ``ratio``
        near 0 are meaningless and must be discarded.
    """
    k = M.shape[0]
    if k == 0:
        return r.clone(), r.new_ones(r.shape[1:])
    if k == 1:
        return r / M[0], torch.ones_like(r[0])
    if k == 2:
        (a, b), (c, d) = M
        det = a * d - b * c
        x = torch.stack((d * r[0] - b * r[1], a * r[1] - c * r[0])) / det
        return x, det / (a * d)
    if k == 3:
        c0, c1, c2 = M[:, 0], M[:, 1], M[:, 2]  # columns, (3, ...)
        # Rows of the adjugate are cross products of the columns.
        adj = torch.stack((_cross(c1, c2), _cross(c2, c0), _cross(c0, c1)))  # (3, 3, ...)
        det = (c0 * adj[0]).sum(0)
        diag = M[0, 0] * M[1, 1] * M[2, 2]
        return (adj * r).sum(1) / det, det / diag
    batch = M.shape[2:]
    Mb = M.reshape(k, k, -1).permute(2, 0, 1)
    x, _ = torch.linalg.solve_ex(Mb, r.reshape(k, -1).mT[..., None])
    diag = torch.diagonal(Mb, dim1=-2, dim2=-1).prod(-1)
    ratio = torch.linalg.det(Mb) / diag
    return x[..., 0].mT.reshape(k, *batch), ratio.reshape(batch)


def _cross(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Cross product over the leading dimension of ``(3, ...)`` tensors."""
    x0, x1, x2 = x
    y0, y1, y2 = y
    return torch.stack((x1 * y2 - x2 * y1, x2 * y0 - x0 * y2, x0 * y1 - x1 * y0))


def inverse_2x2(
    a: torch.Tensor, b: torch.Tensor, c: torch.Tensor, d: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse ``(..., 4)`` (row-major) and determinant ``(...)`` of ``[[a, b], [c, d]]``."""
    det = a * d - b * c
    return torch.stack((d, -b, -c, a), -1).div_(det[..., None]), det


def spd_inverse(H: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of a batch of symmetric matrices and whether each is positive definite.

    Args:
        H: ``(..., q, q)`` symmetric.

    Returns:
        ``(H⁻¹ (..., q, q), spd (...) bool)``; ``H⁻¹`` is meaningless where ``spd`` is False.
    """
    q = H.shape[-1]
    if q == 2:  # the common CBF case, in as few ops as possible
        a, b, c, d = H.flatten(-2).unbind(-1)
        inv, det = inverse_2x2(a, b, c, d)
        return inv.view(H.shape), (a > 0) & (det > 0)
    if q == 1:
        return 1 / H, H[..., 0, 0] > 0
    if q == 3:
        return _ldl_inverse_3x3(H)
    chol, status = torch.linalg.cholesky_ex(H)
    spd = status == 0
    eye = torch.eye(q, dtype=H.dtype, device=H.device)
    return torch.cholesky_inverse(torch.where(spd[..., None, None], chol, eye)), spd
