"""One thin module per CLI subcommand: ``add_subparser(subparsers)`` and ``run(args) -> int``."""
