"""Batches above the simulator: where they run (engines), as tasks, sweeps and runs as a library."""
