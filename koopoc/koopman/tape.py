"""A CasADi expression as data: the instruction tape of an SX Function, and its rebuilding.

A model folder must hold data, never code. A serialised CasADi Function can carry a compiled
library (``jit_serialize="embed"``) whose constructor runs when the file is read, so koopoc never
reads one. A lift or read-out that is not a dense network (an EDMD dictionary, a user's
``Custom`` features, any ``casadi.Function`` of scalar arithmetic) is saved as its *tape*
instead: the SX algorithm, one row per elementary operation,

    [operation, first operand, second operand, result]     plus one constant per row,

with the operations named in the header. Rebuilding replays the rows through ``SX.unary`` and
``SX.binary`` for the operations in :data:`ARITHMETIC` only (arithmetic, comparisons and the
elementary functions); a tape naming anything else (a call, a print, an external) is refused, as
is one whose indices point outside it. So a tape can hold an expression and nothing more.

Examples
--------
>>> import casadi as ca, numpy as np
>>> x = ca.SX.sym("x", 2)
>>> f = ca.Function("lift", [x], [ca.vertcat(x[0] * x[1], ca.sin(x[0]))])
>>> g = from_arrays(*to_arrays(f))
>>> float(abs(np.asarray(g([0.3, 2.0])) - np.asarray(f([0.3, 2.0]))).max())
0.0
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from ..errors import ArgumentError, FileError

#: The elementary operations a tape may hold (CasADi's names without ``OP_``).
ARITHMETIC = ("ADD", "SUB", "MUL", "DIV", "NEG", "EXP", "LOG", "POW", "CONSTPOW", "SQRT", "SQ", "TWICE",
              "SIN", "COS", "TAN", "ASIN", "ACOS", "ATAN", "LT", "LE", "EQ", "NE", "NOT", "AND", "OR",
              "FLOOR", "CEIL", "FMOD", "REMAINDER", "FABS", "SIGN", "COPYSIGN", "IF_ELSE_ZERO", "ERF",
              "FMIN", "FMAX", "INV", "SINH", "COSH", "TANH", "ASINH", "ACOSH", "ATANH", "ATAN2", "EXPM1",
              "LOG1P", "HYPOT", "ASSIGN")
STRUCTURE = ("INPUT", "OUTPUT", "CONST")
#: The most rows a tape may have: a bound on what a file can make koopoc allocate.
MAX_ROWS = 5_000_000

_CODE = {name: getattr(ca, f"OP_{name}") for name in (*STRUCTURE, *ARITHMETIC) if hasattr(ca, f"OP_{name}")}


def to_arrays(fn: ca.Function) -> tuple[dict, np.ndarray, np.ndarray]:
    """The tape of a one-input, one-output Function of dense columns: (header, rows, constants).

    An MX Function is expanded to SX first; one that cannot be (it calls a solver, an external
    library or a generated function), or that holds an operation outside :data:`ARITHMETIC`, is
    refused: it is not an expression.
    """
    if not isinstance(fn, ca.Function) or fn.n_in() != 1 or fn.n_out() != 1:
        raise ArgumentError(f"function: expected a CasADi Function with one input and one output, got {fn!r}")
    if not fn.sparsity_in(0).is_dense() or fn.size2_in(0) != 1 or fn.size2_out(0) != 1:
        raise ArgumentError(f"{fn.name()}: expected a dense column input and a column output, got "
                            f"{fn.sparsity_in(0).dim()} -> {fn.sparsity_out(0).dim()}")
    try:
        expanded = fn if fn.is_a("SXFunction") else fn.expand()
        x = ca.SX.sym("x", fn.size1_in(0))
        sx = ca.Function(fn.name(), [x], [ca.densify(expanded(x))])    # structural zeros written out
    except RuntimeError as exc:
        raise ArgumentError(f"{fn.name()}: cannot be saved as an expression (it does not expand to scalar "
                            f"operations: {str(exc).splitlines()[0]})") from None
    names = {code: name for name, code in _CODE.items()}
    used: list[str] = []
    rows = np.empty((sx.n_instructions(), 4), dtype=np.int64)
    constants = np.zeros(sx.n_instructions())
    for i in range(sx.n_instructions()):
        code = sx.instruction_id(i)
        if code not in names:
            raise ArgumentError(f"{fn.name()}: cannot be saved as an expression (operation {code} is not "
                                f"arithmetic: {sorted(ARITHMETIC)})")
        name = names[code]
        if name not in used:
            used.append(name)
        a = list(sx.instruction_input(i)) + [-1, -1]
        out = list(sx.instruction_output(i))
        if name == "OUTPUT":         # [work] -> (output, nonzero)
            rows[i] = (used.index(name), a[0], out[0], out[1])
        elif name == "CONST":
            rows[i] = (used.index(name), -1, -1, out[0])
            constants[i] = sx.instruction_constant(i)
        else:                        # INPUT: (input, nonzero) -> work; operations: operands -> work
            rows[i] = (used.index(name), a[0], a[1], out[0])
    header = {"operations": used, "n_in": int(fn.size1_in(0)), "n_out": int(fn.size1_out(0)),
              "name": fn.name()}
    return header, rows, constants


def from_arrays(header: dict, rows, constants, *, where: str = "tape") -> ca.Function:
    """Rebuild the SX Function a tape describes, refusing anything that is not an expression."""
    try:
        ops, n_in, n_out = list(header["operations"]), int(header["n_in"]), int(header["n_out"])
        name = str(header.get("name", "f"))
    except (KeyError, TypeError, ValueError) as exc:
        raise FileError(f"{where}: expected a header with operations, n_in, n_out ({exc!r})") from None
    bad = [op for op in ops if op not in _CODE]
    if bad:
        raise FileError(f"{where}: operations {bad} are not arithmetic (allowed: {sorted(_CODE)})")
    rows, constants = np.asarray(rows), np.asarray(constants)
    if rows.ndim != 2 or rows.shape[1] != 4 or rows.dtype.kind not in "iu" or constants.shape != (rows.shape[0],) \
            or not rows.shape[0] <= MAX_ROWS or not 1 <= n_in <= MAX_ROWS or not 1 <= n_out <= MAX_ROWS:
        raise FileError(f"{where}: expected integer rows (n, 4) with n <= {MAX_ROWS}, n constants and 1 <= "
                        f"n_in, n_out <= {MAX_ROWS}, got rows {rows.shape} {rows.dtype}, constants "
                        f"{constants.shape}, n_in {n_in}, n_out {n_out}")
    if rows.size and (rows[:, 0].min() < 0 or rows[:, 0].max() >= len(ops)):
        raise FileError(f"{where}: an operation index outside the header's {len(ops)} operations")
    x = ca.SX.sym("x", n_in)
    work: dict[int, ca.SX] = {}
    out: list = [None] * n_out
    bound = 4 * rows.shape[0] + n_in + 1           # no valid tape needs more work slots than rows

    def slot(i: int, row: int) -> int:
        if not 0 <= i < bound:
            raise FileError(f"{where}: row {row} points outside the tape ({i})")
        return int(i)

    def operand(i: int, row: int) -> ca.SX:
        if i not in work:
            raise FileError(f"{where}: row {row} reads a value never written ({i})")
        return work[i]

    for r, (op, a, b, c) in enumerate(rows.tolist()):
        kind = ops[op]
        if kind == "INPUT":
            if a != 0 or not 0 <= b < n_in:
                raise FileError(f"{where}: row {r} reads input ({a}, {b}) of one input of {n_in}")
            work[slot(c, r)] = x[b]
        elif kind == "OUTPUT":
            if b != 0 or not 0 <= c < n_out:
                raise FileError(f"{where}: row {r} writes output ({b}, {c}) of one output of {n_out}")
            out[c] = operand(a, r)
        elif kind == "CONST":
            work[slot(c, r)] = ca.SX(float(constants[r]))
        elif b < 0:
            work[slot(c, r)] = ca.SX.unary(_CODE[kind], operand(a, r))
        else:
            work[slot(c, r)] = ca.SX.binary(_CODE[kind], operand(a, r), operand(b, r))
    missing = [i for i, v in enumerate(out) if v is None]
    if missing:
        raise FileError(f"{where}: outputs {missing[:5]} are never written")
    return ca.Function(name, [x], [ca.vertcat(*out)], ["x" if name != "decode" else "y"],
                       ["y" if name != "decode" else "x"])
