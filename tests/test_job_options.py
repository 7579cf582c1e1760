"""The command declarations of eatraj/job_options.py: flags typed from a config schema, their
defaults in the help, and a config resolved from the TOML file with the given flags over it."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from eatraj.job_options import add_command, add_schema_flags, resolve_job


@dataclass(frozen=True)
class _Schema:
    form: Literal["lp", "lsq"] = "lp"
    compare: bool = True
    levels: list[float] = field(default_factory=lambda: [0.5, 0.9])
    init: Path | None = None
    seed: int = 0
    hidden: int = 3  # no flag: only the TOML file sets it


FLAGS = [(name, {}, f"the {name}") for name in ("form", "compare", "levels", "init", "seed")]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="t")
    sub = parser.add_subparsers()
    cmd = add_command(sub, "go", lambda args: 0, "go", "Go.", config="TOML file", out="out dir")
    add_schema_flags(cmd, _Schema, FLAGS, show_defaults=True, names={"levels": "--level"})
    return parser


def test_flags_take_the_field_types_and_state_the_defaults(capsys: pytest.CaptureFixture) -> None:
    args = _parser().parse_args(
        [
            "go",
            "--out",
            "o",
            "--form",
            "lsq",
            "--no-compare",
            "--level",
            "0.1",
            "0.2",
            "--seed",
            "4",
        ]
    )
    assert (args.form, args.compare, args.levels, args.seed) == ("lsq", False, [0.1, 0.2], 4)
    assert args.init is None and args.out == Path("o")
    with pytest.raises(SystemExit):
        _parser().parse_args(["go", "--out", "o", "--form", "qp"])  # not one of the choices
    with pytest.raises(SystemExit):
        _parser().parse_args(["go", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for stated in ("the form (default: lp)", "the compare (default: on)", "(default: 0.5 0.9)"):
        assert stated in text


def test_resolve_job_puts_the_given_flags_over_the_toml_file(tmp_path: Path) -> None:
    config = tmp_path / "c.toml"
    config.write_text('form = "lsq"\nseed = 7\nhidden = 5\n')
    args = _parser().parse_args(["go", "--config", str(config), "--out", "o", "--seed", "9"])
    assert resolve_job(_Schema, args) == _Schema(form="lsq", seed=9, hidden=5)
    args = _parser().parse_args(["go", "--out", "o", "--init", "m.safetensors"])
    assert resolve_job(_Schema, args, seed=2) == _Schema(init=Path("m.safetensors"), seed=2)
