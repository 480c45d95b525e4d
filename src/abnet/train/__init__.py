"""Fitting models: data, the training loop, resume, DDP, and the trained policy's control."""

from ..checkpoint import load_checkpoint as load_checkpoint
from ..checkpoint import load_driving_model as load_driving_model
from ..checkpoint import save_checkpoint as save_checkpoint
from ._api import TrainedPolicy as TrainedPolicy
from ._api import generate_data as generate_data
from ._api import load_dataset as load_dataset
from ._api import load_policy as load_policy
from ._api import load_test_set as load_test_set
from ._api import seed_everything as seed_everything
from ._api import to_split as to_split
from ._api import train as train
from ._control import ControlInfo as ControlInfo
from ._driving import DrivingTrainResult as DrivingTrainResult
from ._driving import train_driving as train_driving
from ._logs import read_metrics as read_metrics
from ._loop import NoisySplit as NoisySplit
from ._loop import Split as Split
from ._loop import TrainConfig as TrainConfig
from ._loop import TrainResult as TrainResult
from ._loop import fit as fit
from ._loop import parameter_digest as parameter_digest
from ._pretrained import list_pretrained as list_pretrained
from ._pretrained import load_pretrained as load_pretrained
