"""Worker for ``benchmarks/qp.py``: times the JAX-based QP layers, qpax and cvxpylayers.

Both need numpy >= 2, which the project's dev environment cannot have beside qpth (numpy < 2),
so they live in their own virtual environment and ``benchmarks/qp.py`` starts this file there
as a subprocess::

    python3.11 -m venv /tmp/qp-peers
    /tmp/qp-peers/bin/pip install -r benchmarks/qp_jax_peers.txt
    .venv/bin/python benchmarks/qp.py --peers-python /tmp/qp-peers/bin/python

The worker asks XLA for one intra-op thread before JAX starts (``XLA_FLAGS``), so it computes
on one core like the torch solvers (1 thread); every timed call also reports its process CPU
time, and ``benchmarks/qp.py`` prints CPU / wall time per peer (about 1 when single-threaded).
It is not pinned to a core, as the torch process is not. It speaks JSON lines on
stdin/stdout; problem data and solutions travel as ``.npy`` / ``.npz`` files (a format both
numpy 1 and 2 read). Each timed call measures itself inside this process (the pipe round trip
is not counted) and blocks until JAX has finished computing.

Commands (one JSON object per line, one JSON reply per line):

* ``{"cmd": "load", "path": P, "names": [N, ...]}``: read ``H, F, A, b, c`` from the ``.npz``
  file P (one cell: batch n, m rows, q = 2), build and compile the named peers for that shape
  and run each mode once.
* ``{"cmd": "solve", "name": N, "out": P}``: write peer N's solution ``u`` (n, q) to P.
* ``{"cmd": "time", "name": N, "mode": "fwd" | "fwd+bwd"}``: call once, reply
  ``{"s": wall seconds, "cpu": process CPU seconds}``.
* ``{"cmd": "quit"}``.

Peers (problem ``min 1/2 u'Hu + F'u s.t. A u <= b`` as in ``abnet.qp.solve_qp``):

* ``qpax``: ``qpax.solve_qp_primal`` at its defaults (solver_tol 1e-5, max_iter 30),
  ``jax.vmap`` over the batch and ``jax.jit``; fwd+bwd is ``jax.value_and_grad`` of the same
  random linear loss of u as the torch solvers, w.r.t. F, A and b, jit-compiled as one call.
* ``qpax-tight``: the same with solver_tol 1e-10, max_iter 100 (to compare at abnet's accuracy).
* ``cvxpylayers``: ``cvxpylayers.jax.CvxpyLayer`` (default DIFFCP backend, one job forward and
  backward) on ``1/2 |L u|^2 + F'u`` with L the Cholesky factor of H (``L'L = H``, computed
  when the cell loads; the problem must be DPP, which ``u'Hu`` with H a parameter is not).
  DIFFCP solves each problem of the batch in Python, so it is not jit-compiled, and it is
  skipped for batches above ``CVXPYLAYERS_MAX_BATCH``.
"""

from __future__ import annotations

import json
import os
import sys
import time

CVXPYLAYERS_MAX_BATCH = 1024  # ~2 s per fwd+bwd call at 1024 (2-core machine, 2026-12-16)

os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "")
    + " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
)
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np  # noqa: E402

missing = {}
try:
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
except ImportError:
    jax = None
    missing["qpax"] = missing["cvxpylayers"] = "pip install jax"
if jax is not None:
    try:
        import qpax
    except ImportError:
        missing["qpax"] = "pip install qpax"
    try:
        import cvxpy as cp
        from cvxpylayers.jax import CvxpyLayer
    except ImportError:
        missing["cvxpylayers"] = "pip install cvxpylayers"
if "qpax" in missing:
    missing["qpax-tight"] = missing["qpax"]


def qpax_peer(tol: float | None, max_iter: int | None):
    """``(fwd, fwd_bwd)`` factory of qpax at the given tolerance (None: its defaults)."""
    opts = {} if tol is None else {"solver_tol": tol, "max_iter": max_iter}

    def one(H, F, A, b):
        q = F.shape[-1]
        no_eq = jnp.zeros((0, q), F.dtype)
        return qpax.solve_qp_primal(H, F, no_eq, jnp.zeros((0,), F.dtype), A, b, **opts)

    batched = jax.vmap(one)

    def loss(F, A, b, H, c):
        return jnp.sum(batched(H, F, A, b) * c)

    fwd = jax.jit(batched)
    grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))

    def build(H, F, A, b, c):
        H, F, A, b, c = (jnp.asarray(x) for x in (H, F, A, b, c))
        return (
            lambda: fwd(H, F, A, b).block_until_ready(),
            lambda: jax.block_until_ready(grad(F, A, b, H, c)),
        )

    return build


layers = {}  # m -> CvxpyLayer (the problem's structure depends on m only)


def cvxpylayers_peer(H, F, A, b, c):
    n, m, q = A.shape
    if m not in layers:
        L_p, F_p = cp.Parameter((q, q)), cp.Parameter(q)
        A_p, b_p = cp.Parameter((m, q)), cp.Parameter(m)
        u = cp.Variable(q)
        problem = cp.Problem(
            cp.Minimize(0.5 * cp.sum_squares(L_p @ u) + F_p @ u), [A_p @ u <= b_p]
        )
        layers[m] = CvxpyLayer(problem, parameters=[L_p, F_p, A_p, b_p], variables=[u])
    layer = layers[m]
    L = jnp.asarray(np.linalg.cholesky(H).transpose(0, 2, 1))
    F, A, b, c = (jnp.asarray(x) for x in (F, A, b, c))

    def solve(F, A, b, **serial):
        return layer(L, F, A, b, solver_args={"n_jobs_forward": 1, **serial})[0]

    def loss(F, A, b):
        return jnp.sum(solve(F, A, b, n_jobs_backward=1) * c)

    grad = jax.value_and_grad(loss, argnums=(0, 1, 2))
    return (
        lambda: solve(F, A, b).block_until_ready(),
        lambda: jax.block_until_ready(grad(F, A, b)),
    )


builders = {}
if "qpax" not in missing:
    builders["qpax"] = qpax_peer(None, None)
    builders["qpax-tight"] = qpax_peer(1e-10, 100)
if "cvxpylayers" not in missing:
    builders["cvxpylayers"] = cvxpylayers_peer


def reply(obj):
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def main():
    calls = {}  # name -> (fwd, fwd_bwd) for the loaded cell
    reply({"ready": list(builders), "missing": missing})
    for line in sys.stdin:
        msg = json.loads(line)
        if msg["cmd"] == "quit":
            break
        if msg["cmd"] == "load":
            data = np.load(msg["path"])
            H, F, A, b, c = (data[k] for k in "HFAbc")
            calls, skipped, compile_s = {}, [], {}
            for name in msg["names"]:
                build = builders[name]
                if name == "cvxpylayers" and len(F) > CVXPYLAYERS_MAX_BATCH:
                    skipped.append(name)
                    continue
                start = time.perf_counter()
                calls[name] = build(H, F, A, b, c)
                for call in calls[name]:  # compile (jit) and warm up both modes
                    call()
                compile_s[name] = time.perf_counter() - start
            reply({"loaded": list(calls), "skipped": skipped, "compile_s": compile_s})
        elif msg["cmd"] == "solve":
            fwd = calls[msg["name"]][0]
            np.save(msg["out"], np.asarray(fwd()))
            reply({"ok": True})
        elif msg["cmd"] == "time":
            call = calls[msg["name"]][0 if msg["mode"] == "fwd" else 1]
            start, cpu = time.perf_counter(), time.process_time()
            call()
            reply({"s": time.perf_counter() - start, "cpu": time.process_time() - cpu})
        else:
            reply({"error": f"unknown command {msg['cmd']!r}"})


if __name__ == "__main__":
    main()
