"""The paper's benchmarks end to end: data, the nine models, closed-loop tables and figures.

Above :mod:`abnet.train` and :mod:`abnet.eval`: ``reproduce`` runs Tables 1 and 2 (2D robot,
two-link manipulator), ``reproduce_driving`` Tables 3 and 4 (vision-based driving). Both cache
every finished piece in their output folder, so a rerun (or a resumed, interrupted run) skips
it.
"""

from ._driving import DrivingPlan as DrivingPlan
from ._driving import driving_plan as driving_plan
from ._driving import reproduce_driving as reproduce_driving
from ._robots import ReproducePlan as ReproducePlan
from ._robots import plan_for as plan_for
from ._robots import reproduce as reproduce
