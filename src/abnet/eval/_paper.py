"""Numbers of the paper's Tables 1 (2D robot) and 2 (manipulator), for side-by-side display."""

from __future__ import annotations

__all__ = ["PAPER_TABLES", "TABLE_ROWS"]

# (label, registry model name, heads) in the order of the paper's tables.
TABLE_ROWS: tuple[tuple[str, str, int], ...] = (
    ("E2E", "e2e", 1),
    ("E2Es-MCD", "e2e-mcd", 10),
    ("E2Es-DR", "e2e-dr", 10),
    ("DFB", "dfb", 1),
    ("BNet", "bnet", 1),
    ("BNet-UP", "bnet-up", 10),
    ("ABNet-10-sc", "abnet-sc", 10),
    ("ABNet-10", "abnet", 10),
    ("ABNet-100", "abnet", 100),
)

_KEYS = (
    "mse", "mse_std", "safety", "conservativeness_mean", "conservativeness_std",
    "u1_uncertainty", "u2_uncertainty",
)


def _table(rows: dict[str, tuple[float, ...]]) -> dict[str, dict[str, float]]:
    return {label: dict(zip(_KEYS, values, strict=True)) for label, values in rows.items()}


# Table 1: MSE ± std, SAFETY, CONSER. mean ± std, u1 / u2 UNCERTAINTY.
_ROBOT2D = {
    "E2E": (0.007, 0.004, -14.140, -2.976, 3.770, 0.063, 0.049),
    "E2Es-MCD": (0.004, 0.001, -2.087, -1.341, 0.824, 0.041, 0.026),
    "E2Es-DR": (0.080, 0.006, -35.130, -3.176, 4.299, 0.032, 0.020),
    "DFB": (0.013, 0.003, 36.659, 47.810, 4.377, 0.062, 0.052),
    "BNet": (0.014, 0.006, 5.045, 7.966, 1.287, 0.074, 0.047),
    "BNet-UP": (0.008, 0.004, 5.988, 8.573, 1.738, 0.054, 0.028),
    "ABNet-10-sc": (0.011, 0.007, 5.731, 6.269, 0.319, 0.065, 0.027),
    "ABNet-10": (0.008, 0.005, 12.639, 13.887, 1.323, 0.049, 0.030),
    "ABNet-100": (0.012, 0.006, 10.122, 11.729, 0.816, 0.049, 0.013),
}

# Table 2.
_MANIPULATOR = {
    "E2E": (3.6e-4, 1.7e-4, -11.027, -1.082, 2.992, 0.013, 0.009),
    "E2Es-MCD": (1.1e-4, 7.3e-5, -11.827, 0.162, 2.085, 0.008, 0.005),
    "E2Es-DR": (1.3e-4, 8.5e-5, -11.381, -0.958, 1.875, 0.007, 0.005),
    "DFB": (8.7e-4, 1.9e-4, 2.905, 6.023, 3.110, 0.019, 0.018),
    "BNet": (2.3e-4, 1.2e-4, 0.147, 0.745, 0.505, 0.010, 0.009),
    "BNet-UP": (5.2e-5, 3.2e-5, 0.206, 0.346, 0.098, 0.005, 0.005),
    "ABNet-10-sc": (5.9e-5, 5.5e-5, 0.233, 0.570, 0.360, 0.006, 0.005),
    "ABNet-10": (1.2e-4, 9.6e-5, 0.039, 0.272, 0.443, 0.008, 0.007),
    "ABNet-100": (1.1e-4, 4.4e-5, 0.053, 0.123, 0.177, 0.005, 0.004),
}

PAPER_TABLES: dict[str, dict[str, dict[str, float]]] = {
    "robot2d": _table(_ROBOT2D),
    "manipulator": _table(_MANIPULATOR),
}
