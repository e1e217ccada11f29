"""arthromap: the console entry point that gathers the subcommands of every package."""

__version__ = "0.1.0"
