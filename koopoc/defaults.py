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
    :data:`QP_SOLVER`: the QP solver a problem's MPC settings and the schedule MPC default to
    (the same as :class:`koopoc.KoopmanMPC`'s).
    :data:`IPOPT_QUIET`: IPOPT's options that keep it silent (the data OCPs, the dispatch NLP, NMPC).
Pipeline
    :data:`PRESSURE_MARGIN`: kPa the pipeline's plans keep inside the MAOP and the minimum suction.
"""
from __future__ import annotations

from types import MappingProxyType

__all__ = ["CACHE_ENV", "CACHE_FOLDER", "DATA_CACHE", "IPOPT_QUIET", "NUM_SHIFTS", "NUM_SHIFTS_MIDDLE",
           "PRESSURE_MARGIN", "QP_SOLVER"]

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
#: IPOPT's options (without the ``ipopt.`` prefix) for a silent solve; read-only, so that no
#: caller changes every other's.
IPOPT_QUIET = MappingProxyType({"print_level": 0, "sb": "yes"})

#: kPa, problems/pipeline.py's: three times the shipped model's worst one-step RMS discharge error.
PRESSURE_MARGIN = 150.0
