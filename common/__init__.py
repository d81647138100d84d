"""Pure math and schemas shared by target, host and pipelines (no I/O, clocks or threads)."""

__version__ = "0.1.0"
