"""Per-state error statistics and convex quadratic envelopes of the measurement-set size."""
