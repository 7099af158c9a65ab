"""The jobs' one run-folder maker: every ``koopoc run`` (a problem's or the pipeline's) writes into
a folder of its own under ``--out``."""
from __future__ import annotations

import time
from pathlib import Path

from ..errors import FileError


def run_folder(root, name: str, *, figures: bool = False) -> Path:
    """Create and return ``root/<name>-<YYYYmmdd-HHMMSS>``, made exclusively: when another run
    took that name in the same second, ``-2``, ``-3``, ... is appended, so no run writes into
    another's folder.

    Parameters
    ----------
    root : path-like
        The folder the runs are kept under (``--out``); made when missing.
    name : str
        The run's name, usually the problem's.
    figures : bool, default False
        Also make the run's ``figures/`` subfolder.

    Returns
    -------
    Path
    """
    root = Path(root)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    try:
        root.mkdir(parents=True, exist_ok=True)
        for n in range(1, 10_000):
            folder = root / (f"{name}-{stamp}" if n == 1 else f"{name}-{stamp}-{n}")
            try:
                folder.mkdir()
            except FileExistsError:
                continue
            if figures:
                (folder / "figures").mkdir()
            return folder
    except OSError as exc:
        raise FileError(f"{root}: cannot make a run folder here ({exc.strerror or exc})") from None
    raise FileError(f"{root}: 10,000 runs named {name}-{stamp} already; choose another folder")
