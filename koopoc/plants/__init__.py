"""Built-in plants: the thesis's Dubins car and cart-pole and a forced Van der Pol oscillator; and
adapters for plants known only by their step: a step function (BlackBox) and a gymnasium
environment (Gymnasium, with the ``koopoc[gym]`` extra). The pump pipeline is
:class:`koopoc.pipeline.Pipeline`."""
from .blackbox import BlackBox
from .cartpole import CartPole
from .dubins import DubinsCar
from .gym import Gymnasium
from .vanderpol import VanDerPol

__all__ = ["BlackBox", "CartPole", "DubinsCar", "Gymnasium", "VanDerPol"]
