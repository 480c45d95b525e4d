"""Expert-trajectory datasets: container, normalisation, splits and the .mat loader."""

from ._dataset import NormStats as NormStats
from ._dataset import ReferenceTrajectory as ReferenceTrajectory
from ._dataset import TrajectoryDataset as TrajectoryDataset
from ._dataset import select_test_trajectory as select_test_trajectory
from ._driving import DrivingDataset as DrivingDataset
from ._driving import GenerationReport as GenerationReport
from ._driving import generate_driving_dataset as generate_driving_dataset
from ._mat import load_mat as load_mat
from ._split import merge_every as merge_every
from ._split import split_every as split_every
from ._split import split_trajectories as split_trajectories
