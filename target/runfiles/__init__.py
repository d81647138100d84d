"""The run file: the recorder (process), MCAP chunks, recovery and the target's run store."""
