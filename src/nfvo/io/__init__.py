"""Reading and writing: trajectories (``io.trajectory``) and image sequences (``io.sequences``)."""
