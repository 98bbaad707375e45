"""torch_ballistic: learning ballistic movements of a robot arm with an extended Kohonen map.

A PyTorch reference implementation of Chapter 13 of Ritter, Martinetz &
Schulten, *Neural Computation and Self-Organizing Maps* (1992).
"""

from . import _pk as _pk  # isort: skip - first: pytorch-kinematics' submodules without its __init__ (_pk.py)
from .arm import DEFAULT_GRAVITY as DEFAULT_GRAVITY
from .arm import Arm as Arm
from .arm import Table as Table
from .chain import Chain as Chain
from .checkpoints import load_checkpoint as load_checkpoint
from .checkpoints import save_checkpoint as save_checkpoint
from .dynamics import Trajectory as Trajectory
from .lattice import SKIP_THRESHOLD as SKIP_THRESHOLD
from .lattice import ExtendedKohonenMap as ExtendedKohonenMap
from .metrics import drift as drift
from .metrics import fibonacci_sphere as fibonacci_sphere
from .metrics import gravity_error as gravity_error
from .metrics import impulse_matrices as impulse_matrices
from .metrics import plant_velocity_error as plant_velocity_error
from .metrics import site_errors as site_errors
from .metrics import velocity_error as velocity_error
from .plants import ImpulsePlant as ImpulsePlant
from .plants import MujocoPlant as MujocoPlant
from .plants import PulsePlant as PulsePlant
from .plants import make_plant as make_plant
from .robots import ROBOTS as ROBOTS
from .robots import robot as robot
from .schedules import ExponentialSchedule as ExponentialSchedule
from .training import PRESETS as PRESETS
from .training import TrainConfig as TrainConfig
from .training import Trainer as Trainer
from .training import config_for as config_for
from .training import plain_loop as plain_loop

__version__ = "0.1.0"
