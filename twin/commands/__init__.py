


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
