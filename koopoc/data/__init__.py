"""Data: the Trajectories container and the generators that fill it from a plant."""
from .trajectories import Trajectories
