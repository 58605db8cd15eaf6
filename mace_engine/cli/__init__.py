"""The ``mace`` command line: one module per subcommand, each with ``register(subparsers)``."""
