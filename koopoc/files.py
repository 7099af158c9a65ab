"""Writing folders and files so that a reader never sees them half-written, and their hashes.

A folder is written into a temporary sibling and moved into place in one rename; a file is
written beside its target and replaces it with ``os.replace``. An interrupted write leaves the
old folder or file as it was (and a hidden ``.NAME.tmp-*`` sibling to delete), never a mix.
"""
from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import tempfile
from pathlib import Path

from .errors import FileError


def sha256(path) -> str:
    """The hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _write_atomically(path, write) -> Path:
    """Call ``write(f)`` on a temporary sibling of ``path`` opened for binary writing, then move it
    onto ``path`` with ``os.replace``; on any failure the sibling is removed and ``path`` is as it
    was."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def write_text(path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (a temporary sibling, then ``os.replace``).

    Parameters
    ----------
    path : path-like
        The file to write; its folder must exist.
    text : str
        The content, written as UTF-8.

    Returns
    -------
    Path
    """
    return _write_atomically(path, lambda f: f.write(text.encode("utf-8")))


def save_figure(fig, path, dpi: int = 110) -> Path:
    """Save a matplotlib figure to ``path`` atomically, as :func:`write_text` writes text.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
    path : path-like
        The image file; its suffix names the format (``.png``, ``.pdf``, ...).
    dpi : int, default 110

    Returns
    -------
    Path
    """
    path = Path(path)
    return _write_atomically(path, lambda f: fig.savefig(f, dpi=dpi, format=path.suffix.lstrip(".") or "png"))


@contextlib.contextmanager
def replaced_folder(folder, *, replaceable=lambda old: False):
    """Yield an empty temporary sibling of ``folder``; on success it becomes ``folder``.

    An existing ``folder`` is replaced only when it is empty or ``replaceable(folder)`` says so
    (e.g. it holds a model and nothing else); otherwise a FileError is raised before anything
    is written. The old folder is moved aside, the new one moved in, then the old one removed,
    so at every instant ``folder`` is either the old or the new one, whole.
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise FileError(f"{folder}: expected a folder to write into, got a file")
    if folder.is_dir() and any(folder.iterdir()) and not replaceable(folder):
        raise FileError(f"{folder}: expected an empty folder or one this writer made, got a folder holding "
                        f"other files; choose another folder")
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.tmp-", dir=folder.parent))
    except OSError as exc:
        raise FileError(f"{folder}: cannot write here ({exc.strerror or exc})") from None
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    moved = None
    try:
        if folder.exists():
            moved = Path(tempfile.mkdtemp(prefix=f".{folder.name}.old-", dir=folder.parent)) / folder.name
            os.rename(folder, moved)
        os.rename(tmp, folder)
    except BaseException:
        if moved is not None and not folder.exists():
            os.rename(moved, folder)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if moved is not None:
        shutil.rmtree(moved.parent, ignore_errors=True)


def moved_aside(folder) -> Path:
    """Rename ``folder`` to an unused sibling ``<name>.old-<YYYYmmdd-HHMMSS>[-n]`` and return it."""
    import time

    folder = Path(folder)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for n in range(1, 10_000):
        aside = folder.with_name(f"{folder.name}.old-{stamp}" + (f"-{n}" if n > 1 else ""))
        if not aside.exists():
            os.rename(folder, aside)
            return aside
    raise FileError(f"{folder}: no free name to move it aside")
