"""Tiny datasets and one-line CLI calls shared by the reliability tests.

``render_tiny(out)`` renders 3 states x 2 samples (128 x 128, in-process, about a second);
``run_cli(argv, capsys)`` runs ``eatraj.cli.main`` in-process with the console script's
logging (a stream handler on stderr) and returns ``(exit code, stdout, stderr lines)``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import sys
from pathlib import Path

import pytest

from eatraj.cli import main

TINY_RENDER = """samples_per_state = 2
shard_size = 2
root_seed = 5
workers = 0
[grid]
kind = "list"
states = [[15.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 15.0, 0.0, 0.0, 0.0, 0.0],
          [-15.0, 0.0, 5.0, 0.0, 0.0, 0.0]]
"""


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, list[str]]:
    """``main(argv)`` with stderr logging as the console script has it; ``(rc, out, lines)``."""
    capsys.readouterr()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s: %(message)s"))
    root = logging.getLogger()
    level = root.level
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    try:
        rc = main([str(a) for a in argv])
    finally:
        root.removeHandler(handler)
        root.setLevel(level)
    captured = capsys.readouterr()
    return rc, captured.out, [line for line in captured.err.splitlines() if line.strip()]


def render_tiny(out: Path, capsys: pytest.CaptureFixture[str]) -> Path:
    """Render the tiny dataset into ``out`` (its config next to it); returns ``out``."""
    config = out.parent / f"{out.name}.toml"
    config.write_text(TINY_RENDER)
    rc, _, err = run_cli(["render", "--config", config, "--out", out], capsys)
    assert rc == 0, err
    return out


def snapshot(root: Path) -> dict[str, str]:
    """SHA-256 of every file under ``root`` (relative path -> digest); symlinks by target."""
    files = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        if path.is_symlink():
            files[rel] = "-> " + str(path.readlink())
        elif path.is_file():
            files[rel] = hashlib.sha256(path.read_bytes()).hexdigest()
        elif path.is_dir():
            files[rel] = "<dir>"
    return files


def rewrite_manifest_sha(dataset: Path, shard: int, key: str, data: bytes) -> None:
    """Record ``data``'s SHA-256 as shard ``shard``'s ``key`` checksum in the manifest."""
    path = dataset / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["shards"][str(shard)][key] = hashlib.sha256(data).hexdigest()
    path.write_text(json.dumps(manifest, indent=2) + "\n")
