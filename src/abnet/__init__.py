"""abnet: Attention BarrierNet — safe, scalable neural controllers with differentiable CBF-QPs.

The names below are imported on first use (PEP 562), so that ``import abnet`` and the
``abnet`` command start without importing torch: a Ctrl-C in the first seconds of a command
then ends it with its one ``interrupted`` line, not a traceback from inside an import.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from ._errors import InfeasibleQPError as InfeasibleQPError
from ._version import __version__ as __version__

if TYPE_CHECKING:  # the re-exports, for type checkers and readers
    from .cbf import HOCBF as HOCBF
    from .cbf import ControlAffineSystem as ControlAffineSystem
    from .cbf import SafetyConstraint as SafetyConstraint
    from .nn import ABNet as ABNet
    from .nn import BarrierNet as BarrierNet
    from .nn import certify as certify
    from .nn import merge as merge
    from .qp import solve_qp as solve_qp

_LAZY = {"HOCBF": "cbf", "ControlAffineSystem": "cbf", "SafetyConstraint": "cbf",
         "ABNet": "nn", "BarrierNet": "nn", "certify": "nn", "merge": "nn", "solve_qp": "qp"}
_ROOMS = ("qp", "cbf", "nn", "envs", "experts", "data", "tasks", "models", "checkpoint",
          "train", "eval", "export", "reproduce", "cli", "pretrained")


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    elif name in _ROOMS:
        value = importlib.import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY) | set(_ROOMS))
