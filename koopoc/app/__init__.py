"""The application layer: what the ``koopoc`` command runs, above the library.

- :mod:`~koopoc.app.problems`: finding and loading problem files (``koopoc run dubins``,
  ``koopoc run path/to/mine.py``); the specs they fill (:class:`koopoc.Problem`, ...) are the
  library's.
- :mod:`~koopoc.app.training`: the one training path of a problem's Deep Koopman model (train,
  refit, ensemble members, symmetry augmentation, the bilinear refit), which ``koopoc run``,
  ``koopoc train``, ``koopoc sweep`` and the pipeline job all call.
- :mod:`~koopoc.app.cache`, :mod:`~koopoc.app.cards`, :mod:`~koopoc.app.folders`: the one data
  cache, the one model-card writer and the one run-folder maker of the jobs.
- :mod:`~koopoc.app.run`, :mod:`~koopoc.app.pipeline_job`, :mod:`~koopoc.app.shipping`,
  :mod:`~koopoc.app.sweep`, :mod:`~koopoc.app.sweep_results`, :mod:`~koopoc.app.report`: the jobs
  and their reports.
- :mod:`~koopoc.app.cli`: the command line.

The library (everything in ``koopoc`` outside this package) never imports it.
"""
