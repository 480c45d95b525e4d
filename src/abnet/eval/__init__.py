"""Closed-loop evaluation under input noise and the paper's metrics (Appendix B)."""

from ..data._noise import InputNoise as InputNoise
from ..data._noise import NoiseMode as NoiseMode
from ._closed_loop import ClosedLoopResult as ClosedLoopResult
from ._closed_loop import evaluate as evaluate
from ._driving import DrivingEvalResult as DrivingEvalResult
from ._driving import closed_loop_driving as closed_loop_driving
from ._driving import evaluate_driving as evaluate_driving
from ._filter import InputFilter as InputFilter
from ._metrics import ClosedLoopMetrics as ClosedLoopMetrics
from ._metrics import closed_loop_metrics as closed_loop_metrics
from ._metrics import control_mse as control_mse
from ._metrics import control_uncertainty as control_uncertainty
from ._metrics import crash_rate as crash_rate
from ._metrics import min_barrier as min_barrier
from ._metrics import noise_spread as noise_spread
