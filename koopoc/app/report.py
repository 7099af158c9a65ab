"""Comparison tables of closed-loop runs, as Markdown for report.md and plain text for the terminal."""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..files import write_text
from ..simulate import ClosedLoopResult


@dataclass(frozen=True)
class Row:
    """One line of a comparison table: a controller on one case, and whether it passed.

    A diverged run counts as failed: ``passed`` is False for it whatever was given, since its
    metrics cover only the steps before it left its envelope and could otherwise look good.
    """

    case: str
    controller: str
    result: ClosedLoopResult
    passed: bool | None = None

    def __post_init__(self):
        if self.result.diverged:
            object.__setattr__(self, "passed", False)


COLUMNS = ("case", "controller", "MAE", "RMSE", "max abs error", "solve p50 [ms]", "solve p95 [ms]",
           "failed", "diverged", "pass")


def diverged_cell(result: ClosedLoopResult) -> str:
    """``-``, or when and at which step of how many a run diverged."""
    m = result.metrics
    if not m["diverged"]:
        return "-"
    return f"t = {m['diverged_time']:.2f} s (step {m['diverged_step']} of {m['requested_steps']})"


def _cells(row: Row) -> list[str]:
    m = row.result.metrics
    max_err = max(m["max_abs_error"].values())
    verdict = "-" if row.passed is None else ("yes" if row.passed else "NO")
    return [row.case, row.controller, f"{m['mae']:.3e}", f"{m['rmse']:.3e}", f"{max_err:.3e}",
            f"{m['solve_ms_p50']:.2f}", f"{m['solve_ms_p95']:.2f}", str(m["failed_solves"]),
            diverged_cell(row.result), verdict]


def markdown_table(rows: list[Row]) -> str:
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(_cells(r)) + " |" for r in rows]
    return "\n".join(lines)


def text_table(rows: list[Row]) -> str:
    cells = [list(COLUMNS)] + [_cells(r) for r in rows]
    widths = [max(len(c[i]) for c in cells) for i in range(len(COLUMNS))]
    fmt = lambda c: "  ".join(x.rjust(w) if i > 1 else x.ljust(w) for i, (x, w) in enumerate(zip(c, widths)))  # noqa: E731
    return "\n".join([fmt(cells[0]), "  ".join("-" * w for w in widths)] + [fmt(c) for c in cells[1:]])


def plain_table(rows) -> str:
    """Left-aligned text columns, a rule under the first row: for tables of strings."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(lines[:1] + ["  ".join("-" * w for w in widths)] + lines[1:])


def per_state_table(rows: list[Row]) -> str:
    """Markdown: tracking MAE and RMSE of each state, per row."""
    names = list(rows[0].result.state_names)
    head = ["case", "controller"] + [f"MAE {n}" for n in names] + [f"RMSE {n}" for n in names]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        m = r.result.metrics
        vals = [f"{m['mae_per_state'][n]:.2e}" for n in names] + [f"{m['rmse_per_state'][n]:.2e}" for n in names]
        lines.append("| " + " | ".join([r.case, r.controller] + vals) + " |")
    return "\n".join(lines)


def diverged_section(rows: list[Row]) -> str:
    """Markdown: one line per diverged run (when, which states left the envelope, the envelope's
    bounds on them), or an empty string when none diverged."""
    lines = []
    for r in rows:
        res = r.result
        if not res.diverged:
            continue
        lower, upper = res.envelope
        where = ", ".join(f"{n} = {res.x[res.diverged_step][i]:.3g} outside [{lower[i]:.3g}, {upper[i]:.3g}]"
                          for i, n in enumerate(res.state_names) if n in res.left_envelope)
        lines.append(f"- {r.case}, {r.controller}: stopped at {diverged_cell(res)}: {where}.")
    if not lines:
        return ""
    return ("## Diverged runs\n\nThese runs left the envelope around their reference, were stopped there and count "
            "as failed; their metrics cover the samples up to and including the first one outside.\n\n"
            + "\n".join(lines))


def load_average() -> float | None:
    """The one-minute load average, or None where the platform has none (Windows).

    Returns
    -------
    float or None
    """
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else None


def machine_note(load_before: float | None, network_paths: set, reason: str = "") -> str:
    """What a reader needs to read the report's step times: the machine's cores and load average
    over the run, the one BLAS thread of the closed loops, and, where a Koopman MPC re-lifted a
    network lift, whether that ran in the compiled C kernel or in the fallback (and why).

    Parameters
    ----------
    load_before : float
        The one-minute load average when the run started (:func:`load_average`).
    network_paths : set of str
        Where the controllers' re-lifted network predictions ran: "kernel" (the compiled C
        kernel), "fallback" (``koopoc.mpc.fallback``); empty where none re-lifted a network.
    reason : str
        Why the kernel is not built (``koopoc.mpc.kernel.kernel_library``), for "fallback".

    Returns
    -------
    str
        Markdown, one paragraph.
    """
    load_after = load_average()
    load = ("(load average unknown)" if load_before is None or load_after is None else
            f"at a load average of {load_before:.1f} at the start and {load_after:.1f} at the end")
    note = (f"Step times were measured on {os.cpu_count()} cores {load}; every closed loop ran with one BLAS thread "
            f"(`kp.one_blas_thread`). Compare step times as ratios within this run.")
    if "fallback" in network_paths:
        note += (f" **The re-lifted Koopman MPC predicted in numpy, not in its compiled C kernel** ({reason}): "
                 f"its network ran in numpy and its QPs' small algebra in CasADi (`koopoc.mpc.fallback`, `koopoc.mpc.casadi_algebra`), and its "
                 f"steps are slower than with a C compiler (`cc`/`gcc`, or `$CC`) on the path (on the cart-pole, "
                 f"about twice).")
    elif "kernel" in network_paths:
        note += " The re-lifted Koopman MPC predicted in its compiled C kernel."
    return note


def write_report(folder, title: str, rows: list[Row], *, settings: dict, figures: list[Path],
                 summary: str = "") -> Path:
    """Write ``report.md`` (tables, diverged runs, settings, figures) and ``metrics.json`` under
    ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    diverged = diverged_section(rows)
    parts = [f"# {title}", "", summary, "", "## Comparison", "", markdown_table(rows), ""]
    parts += [diverged, ""] if diverged else []
    parts += ["## Error per state", "", per_state_table(rows), "", "## Settings", "", "```json",
             json.dumps(settings, indent=2, default=_jsonable), "```", "", "## Figures", ""]
    parts += [f"![{p.stem}]({p.relative_to(folder).as_posix()})" for p in figures]
    metrics = [{"case": r.case, "controller": r.controller, "passed": r.passed, **r.result.metrics} for r in rows]
    write_text(folder / "metrics.json", json.dumps(metrics, indent=2))
    # the report last, each file whole: a reader who finds report.md finds everything it names
    return write_text(folder / "report.md", "\n".join(parts) + "\n")


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)
