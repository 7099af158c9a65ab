"""The engines behind :class:`koopoc.KoopmanMPC`, one module each: which one plans is decided by
the model and the options (:func:`koopoc.mpc.koopman.choose_engine`).

- :class:`CondensedMPC` (``condensed_step``): a linear model predicted in the lifted space, the
  condensed QP compiled once into one CasADi Function a step.
- :class:`StructuredMPC` (``multistage``): the same problem with the lifted states kept, solved by
  HPIPM, where the condensed Hessian is ill-conditioned.
- :class:`SequentialMPC` (``sequential``): a bilinear or re-lifted model, a short sequence of
  condensed Gauss-Newton QPs a step.
- :class:`RiccatiMPC` (``riccati``): a re-lifted model without bounds, one compiled Riccati step a call.

Every engine shares :class:`Engine`'s state (the plan, the input in force, the last statistics)
and fallback, and the ``Opti`` reference problem (:class:`OptiProblem`).
"""
from .common import Engine
from .condensed_step import CondensedMPC, condensed_qp
from .multistage import StructuredMPC
from .opti import OptiProblem
from .riccati import RiccatiMPC, why_not_riccati
from .sequential import SequentialMPC

__all__ = ["CondensedMPC", "Engine", "OptiProblem", "RiccatiMPC", "SequentialMPC", "StructuredMPC", "condensed_qp",
           "why_not_riccati"]
