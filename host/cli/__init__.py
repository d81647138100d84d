"""The ``lsctl`` command line (Typer): thin, parses then calls typed functions."""
