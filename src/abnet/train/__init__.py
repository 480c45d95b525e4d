"""Fitting the benchmark models: the model zoo, the training loop, checkpoints, DDP."""

from ._api import TrainedPolicy as TrainedPolicy
from ._api import generate_data as generate_data
from ._api import load_dataset as load_dataset
from ._api import load_policy as load_policy
from ._api import seed_everything as seed_everything
from ._api import to_split as to_split
from ._api import train as train
from ._checkpoint import load_checkpoint as load_checkpoint
from ._checkpoint import save_checkpoint as save_checkpoint
from ._kde import kde_density as kde_density
from ._kde import kde_mode as kde_mode
from ._kde import scott_bandwidth as scott_bandwidth
from ._loop import Split as Split
from ._loop import TrainConfig as TrainConfig
from ._loop import TrainResult as TrainResult
from ._loop import fit as fit
from ._loop import parameter_digest as parameter_digest
from ._models import MODELS as MODELS
from ._models import ModelSpec as ModelSpec
from ._models import Policy as Policy
from ._models import PolicyOutput as PolicyOutput
from ._models import build_policy as build_policy
from ._models import model_names as model_names
from ._tasks import TASKS as TASKS
from ._tasks import Task as Task
from ._tasks import get_task as get_task
