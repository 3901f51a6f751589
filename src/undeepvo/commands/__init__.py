"""Subcommands of the ``undeepvo`` CLI, one module each (see :mod:`undeepvo.cli`)."""
