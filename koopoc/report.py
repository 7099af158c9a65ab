"""Comparison tables of closed-loop runs, as Markdown for report.md and plain text for the terminal."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .simulate import ClosedLoopResult


@dataclass(frozen=True)
class Row:
    """One line of a comparison table: a controller on one case, and whether it passed."""

    case: str
    controller: str
    result: ClosedLoopResult
    passed: bool | None = None


COLUMNS = ("case", "controller", "MAE", "RMSE", "max abs error", "solve p50 [ms]", "solve p95 [ms]",
           "failed", "pass")


def _cells(row: Row) -> list[str]:
    m = row.result.metrics
    max_err = max(m["max_abs_error"].values())
    verdict = "-" if row.passed is None else ("yes" if row.passed else "NO")
    return [row.case, row.controller, f"{m['mae']:.3e}", f"{m['rmse']:.3e}", f"{max_err:.3e}",
            f"{m['solve_ms_p50']:.2f}", f"{m['solve_ms_p95']:.2f}", str(m["failed_solves"]), verdict]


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


def write_report(folder, title: str, rows: list[Row], *, settings: dict, figures: list[Path],
                 summary: str = "") -> Path:
    """Write ``report.md`` (tables, settings, figures) and ``metrics.json`` under ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    parts = [f"# {title}", "", summary, "", "## Comparison", "", markdown_table(rows), "",
             "## Error per state", "", per_state_table(rows), "", "## Settings", "", "```json",
             json.dumps(settings, indent=2, default=_jsonable), "```", "", "## Figures", ""]
    parts += [f"![{p.stem}]({p.relative_to(folder).as_posix()})" for p in figures]
    path = folder / "report.md"
    path.write_text("\n".join(parts) + "\n")
    metrics = [{"case": r.case, "controller": r.controller, "passed": r.passed, **r.result.metrics} for r in rows]
    (folder / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return path


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)
