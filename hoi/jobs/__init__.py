"""Running independent jobs: single-threaded local worker processes, or actors on a Ray cluster."""
