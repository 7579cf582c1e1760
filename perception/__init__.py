"""Keypoint CNN, PnP pose and the perception map ``y = p(x)``."""
