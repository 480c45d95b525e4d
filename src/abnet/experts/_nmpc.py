"""Nonlinear MPC expert for the driving benchmark (Appendix B.3: NMPC ground-truth controls).

Each run solves, at every control period, a finite-horizon optimal control problem on the
curvilinear bicycle (eq. (vehicle)) with CasADi + IPOPT: track a cruise speed and the lane
centre, keep a minimum speed (so the obstacle is passed by steering, not by stopping), stay
inside the lane, and keep ``(s - s0)² + (d - d0)² >= (R + margin)²`` at every node. The plan is
warm-started from the previous solution shifted by one step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from ..envs.driving import DrivingConfig, Scenario

__all__ = ["NMPCConfig", "NMPCExpert", "NMPCInfo"]

_HINT = "the NMPC expert needs casadi: pip install 'abnet[driving]' (or pip install casadi)"


def _casadi():
    try:
        import casadi
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError(_HINT) from err
    return casadi


@dataclass(frozen=True)
class NMPCConfig:
    """Horizon, weights and solver settings of the NMPC expert.

    Attributes:
        horizon: prediction steps (of the env's ``dt``).
        w_speed: weight of (v - v_ref)².
        w_offset: weight of d² (lane centre tracking).
        w_heading: weight of μ².
        w_steer: weight of δ².
        w_accel: weight of u1².
        w_steer_rate: weight of u2².
        min_speed_ratio: v >= ratio * target_speed along the plan (no stopping).
        max_speed_ratio: v <= ratio * target_speed.
        obstacle_margin: extra clearance added to R in the NMPC constraint [m] (covers the
            motion between nodes).
        max_iter: IPOPT iteration limit per solve.
    """

    horizon: int = 25
    w_speed: float = 1.0
    w_offset: float = 0.3
    w_heading: float = 1.0
    w_steer: float = 1.0
    w_accel: float = 0.1
    w_steer_rate: float = 2.0
    min_speed_ratio: float = 0.6
    max_speed_ratio: float = 1.5
    obstacle_margin: float = 0.3
    max_iter: int = 200

    def __post_init__(self) -> None:
        if self.horizon < 2:
            raise ValueError(f"horizon must be >= 2, got {self.horizon}")


@dataclass(frozen=True)
class NMPCInfo:
    """Per-call solver record.

    Attributes:
        success: (N,) bool, IPOPT reported success for the run.
        solve_time: wall-clock seconds of all N solves.
    """

    success: torch.Tensor
    solve_time: float


class NMPCExpert:
    """Batched driver of one IPOPT problem per run (runs are solved one after another).

    Args:
        env_config: the driving setting (dt, target speed, lane, vehicle, radius).
        config: NMPC settings.

    Example:
        >>> from abnet.envs.driving import DrivingEnv
        >>> env = DrivingEnv()
        >>> x, scenario = env.reset(2, seed=0)
        >>> expert = NMPCExpert(env.config)
        >>> u, info = expert(x, scenario)
        >>> u.shape
        torch.Size([2, 2])
    """

    def __init__(self, env_config: DrivingConfig | None = None, config: NMPCConfig | None = None):
        self.env_config = env_config if env_config is not None else DrivingConfig()
        self.config = config if config is not None else NMPCConfig()
        self._solver, self._lbx, self._ubx, self._lbg, self._ubg = self._build()
        self._warm: list[np.ndarray | None] = []

    def reset(self, num_runs: int = 0) -> None:
        """Forget the warm starts (call at the start of every episode)."""
        self._warm = [None] * num_runs

    def _build(self):
        ca = _casadi()
        ec, c = self.env_config, self.config
        veh = ec.vehicle
        n_h, dt = c.horizon, ec.dt
        x = ca.SX.sym("x", 5)
        u = ca.SX.sym("u", 2)
        kap = ca.SX.sym("kappa")

        def f(z):
            beta = ca.atan(veh.l_r / (veh.l_r + veh.l_f) * ca.tan(z[4]))
            s_dot = z[3] * ca.cos(z[2] + beta) / (1 - z[1] * kap)
            return ca.vertcat(
                s_dot,
                z[3] * ca.sin(z[2] + beta),
                z[3] / veh.l_r * ca.sin(beta) - kap * s_dot,
                u[0],
                u[1],
            )

        # One RK4 step of eq. (vehicle), κ constant over the step (same integrator as the env).
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        step = ca.Function("step", [x, u, kap], [x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])

        xs = ca.SX.sym("X", 5, n_h + 1)
        us = ca.SX.sym("U", 2, n_h)
        # Parameters: x0 (5), κ per step (H), s0, d0, R_eff, v_ref.
        p = ca.SX.sym("p", 5 + n_h + 4)
        x0, kaps = p[:5], p[5 : 5 + n_h]
        s0, d0, r_eff, v_ref = p[5 + n_h], p[6 + n_h], p[7 + n_h], p[8 + n_h]
        cost = 0
        gaps, clear = [xs[:, 0] - x0], []
        for k in range(n_h):
            gaps.append(xs[:, k + 1] - step(xs[:, k], us[:, k], kaps[k]))
            z = xs[:, k + 1]
            cost += (
                c.w_speed * (z[3] - v_ref) ** 2
                + c.w_offset * z[1] ** 2
                + c.w_heading * z[2] ** 2
                + c.w_steer * z[4] ** 2
                + c.w_accel * us[0, k] ** 2
                + c.w_steer_rate * us[1, k] ** 2
            )
            clear.append((z[0] - s0) ** 2 + (z[1] - d0) ** 2 - r_eff**2)
        w = ca.vertcat(ca.reshape(xs, -1, 1), ca.reshape(us, -1, 1))
        g = ca.vertcat(*gaps, *clear)
        opts = {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "print_time": False,
            "ipopt.max_iter": c.max_iter,
            "ipopt.tol": 1e-6,
            "ipopt.warm_start_init_point": "yes",
        }
        solver = ca.nlpsol("nmpc", "ipopt", {"x": w, "p": p, "f": cost, "g": g}, opts)

        inf = np.inf
        d_max = 0.5 * ec.lane_width - ec.lane_margin
        x_lo = np.array([-inf, -d_max, -inf, c.min_speed_ratio * ec.target_speed, -veh.max_steer])
        x_hi = np.array([inf, d_max, inf, c.max_speed_ratio * ec.target_speed, veh.max_steer])
        lbx = np.concatenate([np.tile(x_lo, n_h + 1), np.tile(np.array(veh.u_min), n_h)])
        ubx = np.concatenate([np.tile(x_hi, n_h + 1), np.tile(np.array(veh.u_max), n_h)])
        # The initial node is fixed by the equality; free its box so a start outside the
        # box (e.g. below the minimum speed) stays feasible.
        lbx[:5], ubx[:5] = -inf, inf
        n_gap = 5 * (n_h + 1)
        lbg = np.concatenate([np.zeros(n_gap), np.zeros(n_h)])
        ubg = np.concatenate([np.zeros(n_gap), np.full(n_h, inf)])
        return solver, lbx, ubx, lbg, ubg

    def _guess(self, x0: np.ndarray) -> np.ndarray:
        # Constant-speed, zero-control rollout (a cold start for the first call).
        n_h, dt = self.config.horizon, self.env_config.dt
        xs = np.zeros((n_h + 1, 5))
        xs[0] = x0
        for k in range(n_h):
            xs[k + 1] = xs[k]
            xs[k + 1, 0] += xs[k, 3] * dt
        return np.concatenate([xs.reshape(-1), np.zeros(2 * n_h)])

    def __call__(self, x: torch.Tensor, scenario: Scenario) -> tuple[torch.Tensor, NMPCInfo]:
        """First control of each run's optimal plan.

        Args:
            x: (N, 5) current states.
            scenario: the N runs' lanes and obstacles.

        Returns:
            u (N, 2) with the dtype of ``x`` and an :class:`NMPCInfo`.
        """
        if x.ndim != 2 or x.shape[1] != 5:
            raise ValueError(f"x must have shape (N, 5), got {tuple(x.shape)}")
        n = x.shape[0]
        if scenario.num_runs != n:
            raise ValueError(f"scenario must have N={n} runs, got {scenario.num_runs}")
        if len(self._warm) != n:
            self.reset(n)
        c, ec = self.config, self.env_config
        n_h = c.horizon
        xn = x.detach().double().cpu().numpy()
        # κ along the horizon from the predicted progress (previous plan, else constant speed).
        s_pred = np.zeros((n, n_h))
        for i in range(n):
            warm = self._warm[i]
            if warm is None:
                s_pred[i] = xn[i, 0] + xn[i, 3] * ec.dt * np.arange(n_h)
            else:
                s_pred[i] = warm[: 5 * (n_h + 1)].reshape(n_h + 1, 5)[:n_h, 0]
        kappas = scenario.road.curvature_points(torch.as_tensor(s_pred, dtype=x.dtype))
        kappas = kappas.double().numpy()
        ob = scenario.obstacle
        out = np.zeros((n, 2))
        ok = np.zeros(n, dtype=bool)
        t0 = time.perf_counter()
        for i in range(n):
            p = np.concatenate(
                [
                    xn[i],
                    kappas[i],
                    [
                        float(ob.s0[i]),
                        float(ob.d0[i]),
                        float(ob.radius[i]) + c.obstacle_margin,
                        ec.target_speed,
                    ],
                ]
            )
            warm = self._warm[i]
            w0 = self._guess(xn[i]) if warm is None else warm
            sol = self._solver(
                x0=w0, p=p, lbx=self._lbx, ubx=self._ubx, lbg=self._lbg, ubg=self._ubg
            )
            ok[i] = bool(self._solver.stats()["success"])
            w = np.asarray(sol["x"]).reshape(-1)
            xs = w[: 5 * (n_h + 1)].reshape(n_h + 1, 5)
            us = w[5 * (n_h + 1) :].reshape(n_h, 2)
            out[i] = us[0]
            # Shift by one step for the next call's warm start.
            xs_next = np.concatenate([xs[1:], xs[-1:]])
            us_next = np.concatenate([us[1:], us[-1:]])
            self._warm[i] = np.concatenate([xs_next.reshape(-1), us_next.reshape(-1)])
        lo, hi = np.array(ec.vehicle.u_min), np.array(ec.vehicle.u_max)
        u = torch.as_tensor(np.clip(out, lo, hi), dtype=x.dtype)
        return u, NMPCInfo(torch.as_tensor(ok), time.perf_counter() - t0)
