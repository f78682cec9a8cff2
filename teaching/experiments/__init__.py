"""Headless experiments: the spec, presets, block executors, the runner, reports and plots.

This room is the batch side of ``coachlab.teaching``: it runs the headless agents
(:mod:`coachlab.teaching.agents`) over many seeded runs and writes what they learned. The live,
sans-I/O core (the teaching session, its events and the live teacher) never imports it.

- :mod:`.spec`: :class:`~.spec.ExperimentSpec`, the one definition of an experiment's options;
  the ``coachlab experiment`` flags and the ``POST /api/experiments`` body are generated from it.
- :mod:`.presets`: the paper's figures as named specs.
- :mod:`.executors`: where blocks run (this process, a process pool, Ray) behind one interface
  with a stop token and a progress sink.
- :mod:`.runner`: resumable runs (checkpoints) and their results.
- :mod:`.report`, :mod:`.plots`: curves.csv, its JSON twin, summary.json and the PNGs.
"""
