"""Station agent: one per gimbal. Drives the Maestro, reads the IMUs, runs the routine, publishes."""
