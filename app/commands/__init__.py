"""The ``mmitf`` subcommands, by side (``app/cli.py`` is the entry point)."""
