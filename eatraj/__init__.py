"""eatraj: estimation-aware trajectory optimization, composition root.

This package wires the stages (``render``, ``perception``, ``envelope``, ``planner``) into the
``eatraj`` command; the logic lives in the stages.
"""

from importlib import metadata


def package_version() -> str:
    """Installed version of the ``eatraj`` distribution."""
    try:
        return metadata.version("eatraj")
    except metadata.PackageNotFoundError:
        return "0+unknown"
