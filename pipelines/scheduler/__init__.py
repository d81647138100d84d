"""Scheduled analysis of the run store: every new run analysed exactly once."""
