"""Numbers of the paper's Tables 1–4 (2D robot, manipulator, driving), for side-by-side display."""

from __future__ import annotations

__all__ = ["DRIVING_KEYS", "DRIVING_PAPER", "PAPER_TABLES", "TABLE_ROWS"]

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
DRIVING_KEYS = (
    "crash_rate", "pass_rate", "safety", "conservativeness_mean", "conservativeness_std",
    "u1_uncertainty", "u2_uncertainty",
)


def _table(
    keys: tuple[str, ...], rows: dict[str, tuple[float, ...]]
) -> dict[str, dict[str, float]]:
    return {label: dict(zip(keys, values, strict=True)) for label, values in rows.items()}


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
    "robot2d": _table(_KEYS, _ROBOT2D),
    "manipulator": _table(_KEYS, _MANIPULATOR),
}

# Paper Table 3 (no added noise) and Table 4 (50% image noise): CRASH, PASS, SAFETY,
# CONSER. mean, std, u1 and u2 UNCERTAINTY.
DRIVING_PAPER: dict[str, dict[str, dict[str, float]]] = {
    "table3": _table(DRIVING_KEYS, {
        "V-E2E": (0.06, 0.94, -60.297, -0.610, 21.165, 0.443, 0.222),
        "E2Es-MCD": (0.08, 0.92, -60.566, -2.211, 22.343, 0.429, 0.227),
        "E2Es-DR": (0.09, 0.91, -60.572, -1.499, 21.500, 0.431, 0.224),
        "DFB": (0.04, 0.39, -18.114, -0.828, 5.444, 0.513, 0.125),
        "BNet": (0.03, 0.33, -16.694, -4.882, 4.817, 0.724, 0.385),
        "BNet-UP": (0.02, 0.35, -23.252, -5.190, 4.920, 0.726, 0.532),
        "ABNet": (0.0, 1.0, 1.455, 6.132, 2.181, 0.168, 0.316),
        "ABNet-att": (0.0, 1.0, 4.198, 8.053, 1.449, 0.172, 0.269),
        "ABNet-sc": (0.0, 1.0, 2.221, 7.224, 1.667, 0.130, 0.256),
    }),
    "table4": _table(DRIVING_KEYS, {
        "V-E2E": (0.31, 0.69, -59.455, -8.932, 19.741, 0.529, 0.239),
        "E2Es-MCD": (0.28, 0.72, -58.405, -8.116, 20.802, 0.524, 0.232),
        "E2Es-DR": (0.27, 0.73, -60.267, -8.781, 20.910, 0.512, 0.225),
        "DFB": (0.01, 0.37, -13.281, -0.256, 4.348, 0.482, 0.127),
        "BNet": (0.23, 0.37, -45.415, -9.114, 13.382, 0.730, 0.316),
        "BNet-UP": (0.24, 0.39, -44.634, -8.866, 13.167, 0.747, 0.278),
        "ABNet": (0.0, 1.0, 4.268, 8.315, 2.147, 0.151, 0.326),
        "ABNet-att": (0.0, 1.0, 5.986, 7.032, 0.405, 0.118, 0.213),
        "ABNet-sc": (0.0, 1.0, 4.118, 7.515, 1.120, 0.128, 0.255),
    }),
}

