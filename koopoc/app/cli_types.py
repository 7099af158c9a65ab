"""Argument types for the ``koopoc`` command: each checks its value when the command line is read,
so a bad option ends the command at once with one line naming it, before any work starts."""
from __future__ import annotations

import argparse
import math
import os
from datetime import datetime
from pathlib import Path



def integer(low: int, high: int | None = None):
    """An int in [low, high]."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low or (high is not None and value > high):
            span = f">= {low}" if high is None else f"in [{low}, {high}]"
            raise argparse.ArgumentTypeError(f"expected an integer {span}, got {value}")
        return value
    parse.__name__ = "integer"
    return parse


def number(low: float = -math.inf, *, strict: bool = False):
    """A finite float >= low (> low when ``strict``)."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(value) or value < low or (strict and value == low):
            raise argparse.ArgumentTypeError(f"expected a finite number {'>' if strict else '>='} {low:g}, "
                                             f"got {text!r}")
        return value
    parse.__name__ = "number"
    return parse


def timestamp(text: str) -> str:
    """An ISO 8601 time (kept as text: the advisor reads it against the historian's zone)."""
    try:
        datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an ISO 8601 time such as 2026-03-01T12:00:00+00:00, "
                                         f"got {text!r}") from None
    return text


def out_folder(text: str) -> str:
    """A folder that exists or can be made, and can be written in."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"expected a folder, got the file {text!r}")
    existing = path
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"expected a folder that can be written in, got {text!r} "
                                         f"({existing} is not writable)")
    return text


def plain_name(text: str) -> str:
    """A name without path separators (it names a folder under another)."""
    if not text or "/" in text or "\\" in text or text in (".", "..") or "\0" in text:
        raise argparse.ArgumentTypeError(f"expected a plain name without path separators, got {text!r}")
    return text


class Parser(argparse.ArgumentParser):
    """argparse, but an error is one line on stderr (no usage block) and exit code 2."""

    def error(self, message: str):
        self.exit(2, f"koopoc: error: {message}\n")
