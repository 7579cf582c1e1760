"""Tiny datasets and one-line CLI calls shared by the reliability tests.

``render_tiny(out)`` renders 3 states x 2 samples (128 x 128, in-process, about a second);
``run_cli(argv, capsys)`` runs ``eatraj.cli.main`` in-process with the console script's
logging (a stream handler on stderr) and returns ``(exit code, stdout, stderr lines)``;
``cli_argv(*args)`` is the command line of the same call in a separate process;
``error_line(argv, capsys)`` asserts that a bad call exits 1 with one ``eatraj COMMAND: error:``
line on stderr and returns it; ``dead_pid()`` is the id of a process that has ended.
"""

from __future__ import annotations

import hashlib
import json
import logging
import subprocess
import sys
from pathlib import Path

import pytest

from eatraj.cli import main

TINY_STATES = [[15.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 15.0, 0.0, 0.0, 0.0, 0.0]]
TINY_STATES += [[-15.0, 0.0, 5.0, 0.0, 0.0, 0.0]]


def tiny_job(samples_per_state: int, shard_size: int, root_seed: int, states: list) -> str:
    """TOML of an in-process job (``workers = 0``) on the listed ``states``."""
    rows = ", ".join(str(s) for s in states)
    return (
        f"samples_per_state = {samples_per_state}\nshard_size = {shard_size}\n"
        f'root_seed = {root_seed}\nworkers = 0\n[grid]\nkind = "list"\nstates = [{rows}]\n'
    )


TINY_RENDER = tiny_job(2, 2, 5, TINY_STATES)


def cli_argv(*args: object) -> list[str]:
    """The argv of ``python -m eatraj.cli ARGS`` (a separate process)."""
    return [sys.executable, "-m", "eatraj.cli", *map(str, args)]


def dead_pid() -> int:
    """The process id of a child that has already exited (for "left by a killed writer" files)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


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


def error_line(argv: list, capsys: pytest.CaptureFixture[str], command: str | None = None) -> str:
    """``main(argv)`` on a bad input: exit 1 and exactly one line on stderr, which is returned;
    it reads ``eatraj COMMAND: error: ...`` (``command``: by default the words of ``argv``
    before its first option, e.g. ``perception train``; give it for a positional argument)."""
    argv = [str(a) for a in argv]
    if command is None:
        flag = next((k for k, a in enumerate(argv) if a.startswith("-")), len(argv))
        command = " ".join(argv[:flag])
    capsys.readouterr()
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"eatraj {command}: error: "), err
    return err[0]


def config_error(
    command: list[str], toml: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> str:
    """``eatraj COMMAND --config C --out O`` with the TOML text ``toml`` in C (both in
    ``tmp_path``): the one error line (:func:`error_line`); ``O`` is not created."""
    config = tmp_path / "bad.toml"
    config.write_text(toml)
    out = tmp_path / "run"
    line = error_line([*command, "--config", config, "--out", out], capsys)
    assert not out.exists()
    return line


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
