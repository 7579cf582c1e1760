"""Scenarios of ``eatraj plan``: each module here defines ``register(subparsers)``."""
