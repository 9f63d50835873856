"""Subcommands of the ``ads`` command line; each module exposes ``add_arguments`` and ``run``."""
