"""Which controllers a run compares (``koopoc run PROBLEM --controllers ...``): each name a
controller's label in the report, the label of the model a Koopman MPC plans on, or a short name
for a group of them."""
from __future__ import annotations

from ..errors import ArgumentError

#: The short names of ``koopoc run PROBLEM --controllers`` for a problem's run, and the kinds of
#: controller each selects.
PROBLEM_GROUPS = {"nmpc": ("nmpc",), "koopman": ("deep", "edmd"), "deep": ("deep",), "edmd": ("edmd",),
                  "model-free": ("model-free",)}
#: ... and for a pipeline's run.
PIPELINE_GROUPS = {"rule": ("rule",), "koopman": ("koopman",), "nmpc": ("nmpc",)}


def choose(names, labels: dict, groups: dict, problem: str) -> list[str]:
    """The labels of ``labels`` ({label: kind}) that ``names`` select, in the order of ``labels``.

    Parameters
    ----------
    names : sequence of str
        Each a label, the model label of ``KoopmanMPC (<model label>)``, or a key of ``groups``
        (case-insensitive).
    labels : dict
        {controller label: kind} of the run's controllers.
    groups : dict
        {short name: kinds it selects}.
    problem : str
        The problem's name, for the error message.

    Returns
    -------
    list of str
    """
    chosen = set()
    for name in names:
        if name in labels:
            chosen.add(name)
        elif f"KoopmanMPC ({name})" in labels:
            chosen.add(f"KoopmanMPC ({name})")
        elif name.lower() in groups:
            kinds = groups[name.lower()]
            found = {label for label, kind in labels.items() if kind in kinds}
            if not found:
                raise ArgumentError(f"--controllers: {problem} has no {name.lower()} controller; its controllers are "
                                    f"{list(labels)}")
            chosen |= found
        else:
            raise ArgumentError(f"--controllers: expected one of {', '.join(groups)} or a controller of {problem} "
                                f"{list(labels)}, got {name!r}")
    return [label for label in labels if label in chosen]
