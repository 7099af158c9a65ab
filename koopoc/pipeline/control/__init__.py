"""The pipeline's controllers, each following the protocol of :mod:`koopoc.mpc.base`: the schedule
MPC on a learned model (:class:`ScheduleMPC`), the same across station line-ups
(:class:`LineupScheduleMPC`, with the dispatch table :func:`dispatch_lineups`), NMPC on the line's own
equations (:class:`ScheduleNMPC`), and the operators' common-frequency PI rule
(:class:`CommonFrequencyPI`)."""
from .lineups import LineupScheduleMPC, dispatch_lineups
from .rule import CommonFrequencyPI
from .schedule_mpc import ScheduleMPC
from .schedule_nmpc import ScheduleNMPC

__all__ = ["CommonFrequencyPI", "LineupScheduleMPC", "ScheduleMPC", "ScheduleNMPC", "dispatch_lineups"]
