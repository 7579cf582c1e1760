"""Dynamics, the set-valued observability metric, BTR and SCvx planners, observer Monte Carlo."""
