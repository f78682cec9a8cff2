"""Learners: RBF features, linear policy, COACH, policy search, hybrids, simulated teacher."""
