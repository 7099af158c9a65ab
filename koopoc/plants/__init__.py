"""Built-in plants: the thesis's Dubins car and cart-pole, and a forced Van der Pol oscillator."""
from .cartpole import CartPole
from .dubins import DubinsCar
from .vanderpol import VanDerPol

__all__ = ["CartPole", "DubinsCar", "VanDerPol"]
