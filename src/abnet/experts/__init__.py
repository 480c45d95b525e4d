"""Label generators: the HOCBF-QP expert of the robot and manipulator benchmarks."""

from ._cbf_qp import CBFQPExpert as CBFQPExpert
from ._cbf_qp import ExpertInfo as ExpertInfo
from ._cbf_qp import ExpertRollout as ExpertRollout
from ._cbf_qp import JointGoalController as JointGoalController
from ._cbf_qp import UnicycleGoalController as UnicycleGoalController
from ._cbf_qp import generate_dataset as generate_dataset
