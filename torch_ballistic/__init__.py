"""torch_ballistic: learning ballistic movements of a robot arm with an extended Kohonen map.

A PyTorch reference implementation of Chapter 13 of Ritter, Martinetz &
Schulten, *Neural Computation and Self-Organizing Maps* (1992).
"""

from .arm import DEFAULT_GRAVITY as DEFAULT_GRAVITY
from .arm import Arm as Arm
from .arm import Table as Table
from .dynamics import Trajectory as Trajectory

__version__ = "0.1.0"
