"""Options and checks shared by the subcommands."""

import math


def positive_seconds(value: float | None, field: str) -> None:
    """A command-line duration (s): None (not given) or a positive, finite number.

    Raises
    ------
    ConfigError
        Naming ``field`` (the option).
    """
    from sewtwin.errors import ConfigError

    if value is not None and not 0.0 < value < math.inf:
        raise ConfigError(f"expected a positive, finite number of seconds, got {value!r}",
                          field=field)


def positioner_choice(args) -> tuple[str, float | None]:
    """``--positioner`` and ``--transition-budget`` (added by :func:`add_positioner_option`),
    checked before any work.

    Returns
    -------
    option : {"cell", "auto", "max-min"}
    transition_budget_s : float or None, s

    Raises
    ------
    ConfigError
        A budget that is not a positive, finite number of seconds, or one given without
        ``--positioner auto`` or ``max-min``.
    """
    from sewtwin.errors import ConfigError

    budget = args.transition_budget
    if budget is not None and args.positioner not in ("auto", "max-min"):
        raise ConfigError("expected with --positioner auto or max-min",
                          field="--transition-budget")
    positive_seconds(budget, "--transition-budget")
    return args.positioner, budget


def add_positioner_option(parser) -> None:
    """Add ``--positioner cell|auto|max-min`` and ``--transition-budget S``
    (docs/positioner.md) to a subcommand's parser."""
    parser.add_argument(
        "--positioner", choices=("cell", "auto", "max-min"), default="cell",
        help="cell: the cell's positioner schedules (segments marked auto are chosen by "
             "sewtwin); auto: sewtwin chooses the positioner's motion everywhere and times "
             "every transition as fast as the limits allow; max-min: auto, first maximising "
             "the worst-case distance to singularities while sewing (docs/positioner.md)")
    parser.add_argument(
        "--transition-budget", type=float, default=None, metavar="S",
        help="with --positioner auto or max-min: start from the grid search, keeping each "
             "retimed transition's positioner move within what S seconds allow at the "
             "positioner's limits (a shorter cycle at some cost in posture; docs/positioner.md)")
