"""Data: the Trajectories container and the generators that fill it from a plant."""
from .trajectories import Trajectories
from . import historian
from .excitation import random_excitation
from .flatness import dubins_bezier
from .ocp import cartpole_swingup_boundary, ocp_sample
from .joins import Joined, extend_runs, median_step
from .delay import delay_embed, delay_names, delay_size, delay_vector
