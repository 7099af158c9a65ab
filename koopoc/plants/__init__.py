"""Built-in plants: the thesis's Dubins car and cart-pole, a pump pipeline and a forced Van der Pol oscillator."""
from .cartpole import CartPole
from .dubins import DubinsCar
from .pipeline import Pipeline, Segment, Station
from .vanderpol import VanDerPol

__all__ = ["CartPole", "DubinsCar", "Pipeline", "Segment", "Station", "VanDerPol"]
