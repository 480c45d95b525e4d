"""The paper's models (Sec. 4): E2E, E2Es-MCD, E2Es-DR, DFB, BNet, BNet-UP and the ABNets.

State-input models (``build_policy``, the robots of Sec. 4.1-4.2) put the Appendix B MLPs
and the :mod:`abnet.nn` heads on a normalised observation vector; vision models
(``build_driving_model``, Sec. 4.3) put them on the CNN + LSTM backbones of Appendix B.3.
"""

from ._kde import kde_density as kde_density
from ._kde import kde_mode as kde_mode
from ._kde import scott_bandwidth as scott_bandwidth
from ._policy import MODELS as MODELS
from ._policy import ModelSpec as ModelSpec
from ._policy import Policy as Policy
from ._policy import PolicyOutput as PolicyOutput
from ._policy import build_policy as build_policy
from ._policy import check_option as check_option
from ._policy import model_names as model_names
from ._vision import DRIVING_MODELS as DRIVING_MODELS
from ._vision import FC_HIDDEN as FC_HIDDEN
from ._vision import REGIONS as REGIONS
from ._vision import DrivingModel as DrivingModel
from ._vision import DrivingModelConfig as DrivingModelConfig
from ._vision import DrivingOutput as DrivingOutput
from ._vision import attention_masks as attention_masks
from ._vision import batch_hocbf as batch_hocbf
from ._vision import build_driving_model as build_driving_model
from ._vision import check_driving_options as check_driving_options
from ._vision import merge_driving as merge_driving
from ._vision import select_heads as select_heads
