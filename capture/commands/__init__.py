"""One module per ``hdrcap`` subcommand; each has ``register(subparsers)`` and ``run(args)``."""
