"""What the ``eatraj`` process imports and sets up before a command runs (issue 22).

No timings here (benchmarks/bench_startup.py measures them): the tests check the mechanisms, each
in a fresh interpreter where it depends on what was imported first.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from eatraj.cli import build_parser, command_modules

ALL = ["envelope", "measure", "perception", "pipeline", "plan", "render"]


def _fresh(code: str, env: dict[str, str] | None = None) -> str:
    """Run ``code`` in a new interpreter; its stdout."""
    base = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    done = subprocess.run(
        [sys.executable, "-c", code], env={**base, **(env or {})}, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_only_the_named_command_is_registered() -> None:
    assert command_modules(["plan", "rendezvous", "--out", "x"]) == ["plan"]
    assert command_modules(["-v", "--allow-large", "render", "--out", "x"]) == ["render"]
    for argv in ([], ["--help"], ["-h", "plan"], ["--version"], ["no-such-command"], None):
        assert command_modules(argv) == ALL, argv
    args = build_parser(["plan", "rendezvous", "--rollouts", "2", "--out", "d"]).parse_args(
        ["plan", "rendezvous", "--rollouts", "2", "--out", "d"]
    )
    assert (args.command, args.subcommand, args.rollouts) == ("plan", "rendezvous", 2)


def test_bad_plan_input_is_refused_before_cvxpy_and_pandas_load(tmp_path: Path) -> None:
    out = tmp_path / "run"
    code = (
        "import sys; from eatraj.cli import main; "
        f"rc = main(['plan', 'rendezvous', '--rollouts', '0', '--out', {str(out)!r}]); "
        "print(rc, 'cvxpy' in sys.modules, 'pandas' in sys.modules)"
    )
    assert _fresh(code) == "1 False False"
    assert not out.exists()


def test_one_openblas_thread_unless_the_environment_says() -> None:
    code = "import os, eatraj.cli; print(os.environ['OPENBLAS_NUM_THREADS'])"
    assert _fresh(code) == "1"
    assert _fresh(code, {"OPENBLAS_NUM_THREADS": "2"}) == "2"
