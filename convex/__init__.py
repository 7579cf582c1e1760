"""Convex-solver plumbing shared by every layer (bottom layer: imports only numpy and cvxpy)."""
