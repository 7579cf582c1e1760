"""Subcommands of ``eatraj``: each module here defines ``register(subparsers)``.

A module's ``register`` adds its parser(s) and sets ``func`` (called with the parsed
namespace, returning an exit code). Modules import their stage lazily inside ``func`` so that
``eatraj --help`` stays fast and imports no torch or pybullet.
"""
