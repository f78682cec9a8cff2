"""Sub-commands of the coachlab CLI, one module each."""
