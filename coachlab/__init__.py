"""coachlab: teach simulated robots by human corrective feedback (COACH, policy search, hybrids)."""

__version__ = "0.1.0"
