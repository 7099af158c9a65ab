"""Built-in plants: the thesis's Dubins car and cart-pole, a pump pipeline and a forced Van der Pol
oscillator; and adapters for plants known only by their step: a step function (BlackBox) and a
gymnasium environment (Gymnasium, with the ``koopoc[gym]`` extra)."""
from .blackbox import BlackBox
from .cartpole import CartPole
from .dubins import DubinsCar
from .gym import Gymnasium
from .pipeline import Pipeline, Segment, Station
from .vanderpol import VanDerPol

__all__ = ["BlackBox", "CartPole", "DubinsCar", "Gymnasium", "Pipeline", "Segment", "Station", "VanDerPol"]
