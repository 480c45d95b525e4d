"""Vision-based driving (Sec. 4.3, Appendix B.3): Frenet bicycle, procedural camera, env."""

from ._env import CAR_SHAPES as CAR_SHAPES
from ._env import DrivingConfig as DrivingConfig
from ._env import DrivingEnv as DrivingEnv
from ._env import DrivingMetrics as DrivingMetrics
from ._env import DrivingSimulator as DrivingSimulator
from ._env import Scenario as Scenario
from ._env import driving_lower_floor as driving_lower_floor
from ._env import driving_metrics as driving_metrics
from ._render import Appearance as Appearance
from ._render import Camera as Camera
from ._render import render_frames as render_frames
from ._render import sample_appearance as sample_appearance
from ._render import save_gif as save_gif
from ._road import Road as Road
from ._road import sample_roads as sample_roads
from ._vehicle import CONTROL_DIM as CONTROL_DIM
from ._vehicle import STATE_DIM as STATE_DIM
from ._vehicle import Obstacle as Obstacle
from ._vehicle import VehicleParams as VehicleParams
from ._vehicle import driving_hocbf as driving_hocbf
from ._vehicle import obstacle_barrier as obstacle_barrier
from ._vehicle import rk4_step as rk4_step
from ._vehicle import vehicle_drift as vehicle_drift
from ._vehicle import vehicle_dynamics as vehicle_dynamics
from ._vehicle import vehicle_input as vehicle_input
from ._vehicle import vehicle_system as vehicle_system
