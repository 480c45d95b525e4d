"""Neural layers: stacked MLP / CNN / LSTM backbones, ABNet / BarrierNet, merging, certification."""

from ..cbf import CERTIFY_TOL as CERTIFY_TOL
from ..cbf import FAILURES as FAILURES
from ..cbf import Certificate as Certificate
from ..cbf import certify as certify
from ._abnet import ABNet as ABNet
from ._abnet import ABNetInfo as ABNetInfo
from ._abnet import BarrierNet as BarrierNet
from ._merge import merge as merge
from ._merge import tie_lower as tie_lower
from ._stacked import StackedMLP as StackedMLP
from ._vision import CNN_LAYERS as CNN_LAYERS
from ._vision import LSTM_SIZE as LSTM_SIZE
from ._vision import GroupedCNN as GroupedCNN
from ._vision import StackedLSTM as StackedLSTM
