"""Label generators: the HOCBF-QP expert (robot, manipulator) and the NMPC expert (driving)."""

from ._cbf_qp import CBFQPExpert as CBFQPExpert
from ._cbf_qp import ExpertInfo as ExpertInfo
from ._cbf_qp import ExpertRollout as ExpertRollout
from ._cbf_qp import JointGoalController as JointGoalController
from ._cbf_qp import TaskSpaceGoalController as TaskSpaceGoalController
from ._cbf_qp import UnicycleGoalController as UnicycleGoalController
from ._cbf_qp import generate_dataset as generate_dataset
from ._cbf_qp import generation_settings as generation_settings
from ._nmpc import NMPCConfig as NMPCConfig
from ._nmpc import NMPCExpert as NMPCExpert
from ._nmpc import NMPCInfo as NMPCInfo
