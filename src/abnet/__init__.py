"""abnet: Attention BarrierNet — safe, scalable neural controllers with differentiable CBF-QPs."""

from importlib.metadata import PackageNotFoundError, version

from ._errors import InfeasibleQPError as InfeasibleQPError

try:
    __version__ = version("abnet")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"
