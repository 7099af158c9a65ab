"""The defaults that more than one module uses, each named once.

A default that two modules spell as the same literal drifts apart the first time one of them is
changed; here each has one name, and the modules (and the problem files) use it.

Training
    :data:`NUM_SHIFTS` and :data:`NUM_SHIFTS_MIDDLE`: the prediction and linearity windows of the
    Deep Koopman loss (thesis eqs. 3.21-3.29; Lusch et al.'s ``num_shifts``, ``num_shifts_middle``),
    for training, for a model's loss terms and for the sweep's and the model card's yardstick.
Data cache
    :data:`CACHE_ENV`, :data:`CACHE_FOLDER` and :data:`DATA_CACHE`: where generated data sets and
    synthesized historians are kept (see :func:`koopoc.resources.cache_dir`).
Solvers
    :data:`QP_SOLVER`: the QP solver :class:`koopoc.KoopmanMPC`, a problem's MPC settings and the
    schedule MPC default to; :data:`QP_SOLVERS`: the QP solvers (CasADi ``conic`` plugins) the
    Koopman MPCs take, each with the options koopoc gives it (a caller's ``solver_options`` go over them).
    :data:`IPOPT_QUIET`: IPOPT's options that keep it silent (the data OCPs, the dispatch NLP, NMPC).
Pipeline
    :data:`PRESSURE_MARGIN`: kPa the pipeline's plans keep inside the MAOP and the minimum suction.
"""
from __future__ import annotations

from types import MappingProxyType

__all__ = ["CACHE_ENV", "CACHE_FOLDER", "DATA_CACHE", "IPOPT_QUIET", "NUM_SHIFTS", "NUM_SHIFTS_MIDDLE",
           "PRESSURE_MARGIN", "QP_SOLVER", "QP_SOLVERS"]

#: Sp: the steps over which the loss compares the model's predictions with the data.
NUM_SHIFTS = 7
#: T: the one-step-apart comparisons of the linearity loss.
NUM_SHIFTS_MIDDLE = 7

#: The environment variable that names the data cache's folder.
CACHE_ENV = "KOOPOC_CACHE"
#: The cache's folder under ``$XDG_CACHE_HOME`` (else ``~/.cache``) when :data:`CACHE_ENV` is unset.
CACHE_FOLDER = "koopoc"
#: The subfolder of the cache that holds the generated data sets.
DATA_CACHE = "data"

#: The QP solver of the Koopman MPCs (DAQP: the fastest on the condensed QPs measured).
QP_SOLVER = "daqp"
#: The QP solvers of the Koopman MPCs, each with koopoc's options for it: qpOASES silent; OSQP
#: silent and to tolerances of 1e-10 (its own are 1e-3), near the active-set solvers' solutions.
#: Read-only at every level; :func:`koopoc.mpc.options.merged_solver_options` gives a plain copy merged
#: with a caller's.
QP_SOLVERS = MappingProxyType({
    "daqp": MappingProxyType({}),
    "qpoases": MappingProxyType({"printLevel": "none"}),
    "osqp": MappingProxyType({"osqp": MappingProxyType({"verbose": False, "eps_abs": 1e-10, "eps_rel": 1e-10,
                                                        "max_iter": 20000})}),
})
#: IPOPT's options (without the ``ipopt.`` prefix) for a silent solve; read-only, so that no
#: caller changes every other's.
IPOPT_QUIET = MappingProxyType({"print_level": 0, "sb": "yes"})

#: kPa, problems/pipeline.py's: three times the shipped model's worst one-step RMS discharge error.
PRESSURE_MARGIN = 150.0
