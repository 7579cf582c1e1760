"""The shipped keypoint model: the one default weights file of every perception command."""

from __future__ import annotations

from pathlib import Path

DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "data" / "models" / "keypoint_cnn.safetensors"
"""``data/models/keypoint_cnn.safetensors`` (provenance and numbers: docs/perception.md)."""
