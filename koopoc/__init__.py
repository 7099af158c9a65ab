"""koopoc: learn linear models of controlled nonlinear plants in a lifted space, control with convex MPC."""
from . import analysis, data, defaults, plants
from .blas import one_blas_thread
from .data import Trajectories
from .errors import ArgumentError, FileError, KoopocError, MissingExtra, SolverError, TrainingError
from .koopman import EDMD, DelayObserver, KalmanFilter, LiftedModel, dictionaries, load
from .mpc import KoopmanMPC, NMPC
from .mpc.artifact import load_controller, save_controller
from .mpc.export_c import export_c
from .plant import Plant
from .problem import (DataSpec, HistorianSpec, ModelSpec, MPCSpec, PipelineProblem, Problem, ScheduleScenario,
                      SetpointTask, TrackingTask)
from .simulate import ClosedLoopResult, simulate

__version__ = "0.1.0"
__all__ = ["ArgumentError", "ClosedLoopResult", "DataSpec", "DeepKoopman", "DelayObserver", "EDMD", "FileError", "KalmanFilter", "KoopmanMPC", "KoopocError", "LiftedModel", "MissingExtra",
           "HistorianSpec", "MPCSpec", "ModelSpec", "NMPC", "PipelineProblem", "Plant", "Problem", "ScheduleScenario", "SetpointTask", "SolverError", "TrackingTask", "TrainingError", "Trajectories",
           "analysis", "data", "defaults", "dictionaries", "export_c", "load", "load_controller", "one_blas_thread", "pipeline", "plants", "save_controller",
           "simulate"]


def __getattr__(name):
    # kp.DeepKoopman imports torch on first use only: `import koopoc` and `kp.load` stay torch-free.
    if name == "DeepKoopman":
        from .koopman import learner_class

        return learner_class()
    if name == "pipeline":     # the industrial case loads on first use: the core never needs it
        import importlib

        return importlib.import_module(".pipeline", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
