"""Where koopoc finds what it ships (the problems and the trained models) and keeps its caches,
independent of the working directory.

- The shipped problems and models: the source checkout's ``problems/`` and ``models/`` when koopoc
  runs from one (an editable install), else the copies ``pip install`` puts under
  ``<prefix>/share/koopoc/``.
- The data cache (generated data sets, synthesized historians): ``$KOOPOC_CACHE`` if set, else
  ``$XDG_CACHE_HOME/koopoc``, else ``~/.cache/koopoc``. Delete it at any time; entries are keyed by
  everything that made them and are made again when missing.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

from .defaults import CACHE_ENV, CACHE_FOLDER
from .errors import KoopocError


def root() -> Path:
    """The folder holding the shipped ``problems/`` and ``models/``."""
    checkout = Path(__file__).resolve().parent.parent
    for candidate in (checkout, Path(sys.prefix) / "share" / "koopoc"):
        if (candidate / "problems").is_dir():
            return candidate
    raise KoopocError(f"problems: no shipped problems found (looked in {checkout} and "
                      f"{Path(sys.prefix) / 'share' / 'koopoc'}); reinstall koopoc")


def problems_dir() -> Path:
    return root() / "problems"


def cache_dir() -> Path:
    """The data cache's folder (see the module docstring); not created here."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = Path(os.environ["XDG_CACHE_HOME"]) if os.environ.get("XDG_CACHE_HOME") else Path.home() / ".cache"
    return base / CACHE_FOLDER
