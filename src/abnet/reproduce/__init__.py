"""The paper's benchmarks end to end: data, the nine models, closed-loop tables and figures.

Above :mod:`abnet.train` and :mod:`abnet.eval`: ``reproduce("robot2d" | "manipulator")``
runs Tables 1 and 2, ``reproduce("driving")`` Tables 3 and 4. Every finished piece is cached
in the output folder, so a rerun (or a resumed, interrupted run) skips it.
"""

from ._api import reproduce as reproduce
