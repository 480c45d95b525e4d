"""Batched torch simulators of the paper's benchmarks and their Gymnasium wrappers."""

from . import driving as driving
from ._base import BatchedEnv as BatchedEnv
from ._base import ObstacleGoalEnv as ObstacleGoalEnv
from ._base import StepInfo as StepInfo
from ._base import rk4_step as rk4_step
from ._gym import DrivingGymEnv as DrivingGymEnv
from ._gym import GymEnv as GymEnv
from ._gym import ManipulatorGymEnv as ManipulatorGymEnv
from ._gym import Robot2DGymEnv as Robot2DGymEnv
from ._registration import GYM_ENVS as GYM_ENVS
from ._registration import register_gym_envs as register_gym_envs
from ._safety import SafetyFilterWrapper as SafetyFilterWrapper
from ._safety import driving_filter as driving_filter
from .driving import DrivingConfig as DrivingConfig
from .driving import DrivingEnv as DrivingEnv
from .manipulator import Manipulator as Manipulator
from .robot2d import Robot2D as Robot2D

register_gym_envs()
