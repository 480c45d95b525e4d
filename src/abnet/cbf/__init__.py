"""Control-affine systems, safety constraints, HOCBF QP rows by autodiff, certificates, filters."""

from ._certify import CERTIFY_TOL as CERTIFY_TOL
from ._certify import FAILURES as FAILURES
from ._certify import Certificate as Certificate
from ._certify import certify as certify
from ._class_k import CUBIC as CUBIC
from ._class_k import LINEAR as LINEAR
from ._class_k import ClassK as ClassK
from ._feasibility import FeasibilityInfo as FeasibilityInfo
from ._feasibility import check_feasibility as check_feasibility
from ._feasibility import lower_penalty_floor as lower_penalty_floor
from ._filter import FilterInfo as FilterInfo
from ._filter import SafetyFilter as SafetyFilter
from ._hocbf import HOCBF as HOCBF
from ._hocbf import HOCBFTerms as HOCBFTerms
from ._hocbf import detect_relative_degree as detect_relative_degree
from ._system import ControlAffineSystem as ControlAffineSystem
from ._system import SafetyConstraint as SafetyConstraint
