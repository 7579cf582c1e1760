"""eatraj: estimation-aware trajectory optimization, composition root.

This package wires the stages (``render``, ``perception``, ``envelope``, ``planner``) into the
``eatraj`` command; the logic lives in the stages.
"""
