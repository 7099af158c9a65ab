"""The industrial case: pump stations in series on a crude line, learned from its historian and run
against delivery schedules.

- :mod:`~koopoc.pipeline.line`: the line itself (:class:`Pipeline`, a :class:`koopoc.Plant`).
- :mod:`~koopoc.pipeline.names`: what each station's signals are called (:class:`StationNames`).
- :mod:`~koopoc.pipeline.dispatch`: the steady dispatch, cheapest and common-frequency.
- :mod:`~koopoc.pipeline.synthesis`: a historian recorded under operators (:func:`synthesize`).
- :mod:`~koopoc.pipeline.control`: the schedule MPC on a learned model, across line-ups, NMPC on
  the line's equations, and the operators' PI rule.
- :mod:`~koopoc.pipeline.schedule`: a controller against a delivery schedule on the true line.
- :mod:`~koopoc.pipeline.advisor`: recommended set points from a model, the historian and a schedule.

The core (plants, data, koopman, mpc, simulate, analysis) never imports this package; the jobs
``koopoc run pipeline`` and ``koopoc train pipeline`` are the application's
(:mod:`koopoc.app.pipeline_job`).

Examples
--------
>>> import koopoc as kp
>>> line = kp.pipeline.Pipeline()
>>> [s.name for s in line.stations]
['HS', 'WR', 'GL', 'NB', 'SF']
>>> line.stations[2].names.discharge
'Pd_GL'
"""
from . import dispatch, names
from .advisor import Advice, advise
from .control import CommonFrequencyPI, LineupScheduleMPC, ScheduleMPC, ScheduleNMPC, dispatch_lineups
from .line import Pipeline, Segment, Station
from .names import StationNames, pipeline_tags
from .schedule import Schedule, ScheduleRun, run_schedule
from .synthesis import Historian, synthesize

__all__ = ["Advice", "CommonFrequencyPI", "Historian", "LineupScheduleMPC", "Pipeline", "Schedule", "ScheduleMPC",
           "ScheduleNMPC", "ScheduleRun", "Segment", "Station", "StationNames", "advise", "dispatch",
           "dispatch_lineups", "names", "pipeline_tags", "run_schedule", "synthesize"]
