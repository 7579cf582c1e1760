"""Every default the docs state equals the dataclass default it documents.

Two kinds of checks: (1) the defaults tables of the docs (``| `key` | default | ... |`` rows;
each backticked key in the first cell is a field of the table's dataclass and the second cell
lists the values in the same order, with units after a number ignored), and (2) defaults
stated in prose (README, docs, ``--help``), one regular expression per statement whose groups
are compared with the values the code uses.
"""

from __future__ import annotations

import ast
import dataclasses
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _value(text: str) -> Any:
    """A documented value: a number (units after it ignored), quoted string, bool, none, list."""
    text = text.strip().strip("`").strip()
    if text in ("none", "None"):
        return None
    if text in ("true", "false"):
        return text == "true"
    if text.startswith("[") and "]" in text:
        body = text[1 : text.index("]")]
        return [_value(v) for v in body.split(",")] if body.strip() else []
    if text.startswith('"'):
        return text.split('"')[1]
    number = re.match(r"^-?[\d,]*\.?\d+(?:e-?\d+)?", text)
    if number is None:
        raise ValueError(f"not a documented value: {text!r}")
    return float(number.group(0).replace(",", ""))


def _split(cell: str) -> list[str]:
    """Comma-separated values of a cell, commas inside brackets kept."""
    parts, depth, current = [], 0, ""
    for ch in cell:
        depth += ch == "["
        depth -= ch == "]"
        if ch == "," and depth == 0:
            parts.append(current)
            current = ""
        else:
            current += ch
    return [p.strip() for p in [*parts, current] if p.strip()]


def _same(documented: Any, actual: Any) -> bool:
    if isinstance(actual, tuple):
        actual = list(actual)
    if isinstance(documented, list) and isinstance(actual, list):
        return len(documented) == len(actual) and all(map(_same, documented, actual))
    if isinstance(documented, float) and isinstance(actual, int | float):
        return not isinstance(actual, bool) and np.isclose(documented, actual, rtol=1e-9)
    return documented == actual


def _table_rows(path: Path, header: str) -> list[tuple[list[str], str]]:
    """``(keys, default cell)`` of the table whose header row starts with ``header``."""
    lines = path.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header))
    rows = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]]
        rows.append((re.findall(r"`(\w+)`", cells[0]), cells[1]))
    return rows


def _rendezvous_scenario() -> Any:
    from planner.rendezvous_scenario import RendezvousScenario

    return RendezvousScenario()


def _rendezvous_scvx() -> Any:
    from planner.rendezvous_scenario import RENDEZVOUS_SCVX

    return RENDEZVOUS_SCVX


TABLES = [
    ("docs/rendezvous.md", "| parameter | default | why |", _rendezvous_scenario, 8),
    ("docs/rendezvous.md", "| setting (`[scvx]`) | default | meaning |", _rendezvous_scvx, 14),
]
"""(doc, table header, the documented dataclass instance, least number of values checked)."""


@pytest.mark.parametrize(("doc", "header", "instance", "least"), TABLES)
def test_defaults_tables_match_the_dataclasses(
    doc: str, header: str, instance: Callable[[], Any], least: int
) -> None:
    obj = instance()
    fields = {f.name for f in dataclasses.fields(obj)}
    checked = 0
    for keys, cell in _table_rows(ROOT / doc, header):
        values = _split(cell)
        if not keys or any(k not in fields for k in keys) or len(values) != len(keys):
            continue  # a row about several things, or values with words (the "why" rows)
        for key, text in zip(keys, values, strict=True):
            try:
                documented = _value(text)
            except ValueError:
                continue
            assert _same(documented, getattr(obj, key)), f"{doc}: {key} = {text}"
            checked += 1
    assert checked >= least, f"{doc}: only {checked} defaults could be read from the table"


def _pipeline() -> Any:
    from eatraj.pipeline_config import PipelineConfig

    return PipelineConfig()


def _pipeline_values(table: str, *names: str) -> Callable[[], list[Any]]:
    """The default pipeline config's values of ``names`` in its table ``table`` (dotted)."""

    def values() -> list[Any]:
        obj = _pipeline()
        for part in table.split("."):
            obj = getattr(obj, part)
        return [getattr(obj, name) for name in names]

    return values


def _poles() -> list[float]:
    from planner.observer import default_poles

    poles = default_poles(6)
    return [poles[0], poles[-1]]


def _btr_settings_in_docs() -> dict[str, Any]:
    text = (ROOT / "docs/planner.md").read_text()
    call = re.search(r"BTRSettings\(([^)]*)\)", text).group(1)
    node = ast.parse(f"f({' '.join(call.split())})").body[0].value
    return {kw.arg: ast.literal_eval(kw.value) for kw in node.keywords}


def _returned_names(function: Callable) -> list[str]:
    doc = function.__doc__ or ""
    return re.search(r"return ``\(([^)]*)\)``", doc).group(1).replace(" ", "").split(",")


def _solve_with_fallback() -> list[str]:
    from planner.solve import solve_with_fallback

    return _returned_names(solve_with_fallback)


def _cfg(module: str, name: str) -> Callable[[], Any]:
    def make() -> Any:
        import importlib

        return getattr(importlib.import_module(module), name)()

    return make


PROSE: list[tuple[str, str, Callable[[], list[Any]]]] = [
    (
        "docs/pipeline.md",
        r"\| `workers`, `engine`, `scheduler` \|[^|]*\| (\d+), `\"(\w+)\"`, (none) \|",
        lambda: [_pipeline().workers, _pipeline().engine, _pipeline().scheduler],
    ),
    (
        "docs/pipeline.md",
        r"\| `\[measure\]` \|[^\n]*\| (\d+), (\d+), (\d+), `(\[[^\]]*\])`; grid below \|",
        _pipeline_values(
            "measure", "samples_per_state", "root_seed", "shard_size", "range_edges_m"
        ),
    ),
    (
        "docs/pipeline.md",
        r"\| `\[envelope\]` \|[^\n]*\| `(\w+)`, `(\w+)`, holdout ([\d.]+), `coords = (\[[^\]]*\])`"
        r", `compare = (\w+)`, `empty_states = (\"\w+\")`, `calibrate = (\w+)`, "
        r"`alpha = ([\d.]+)`, `calibration_range_edges_m = (\[[^\]]*\])`, "
        r"`calibration_sun_edges_deg = (\[[^\]]*\])`[^|]*, `symmetry = (\[[^\]]*\])` \|",
        lambda: [
            _pipeline().envelope.estimators[0],
            *_pipeline_values(
                "envelope",
                *("form", "holdout", "coords", "compare", "empty_states", "calibrate", "alpha"),
                *("calibration_range_edges_m", "calibration_sun_edges_deg", "symmetry"),
            )(),
        ],
    ),
    (
        "docs/pipeline.md",
        r"\| `\[plan\]` \|[^\n]*\| `(\[[^\]]*\])`, (\w+), the rendezvous defaults \((\d+) nodes, "
        r"dt (\d+) s",
        lambda: [
            _pipeline().plan.lambda_obs,
            _pipeline().plan.within_measured_range,
            _pipeline().plan.scenario.nodes,
            _pipeline().plan.scenario.dt,
        ],
    ),
    (
        "docs/pipeline.md",
        r"\| `\[plan\]` \|[^\n]*\| [^\n]*`safe_keepout` (\w+): `keepout_delta` ([\d.]+) \|",
        lambda: [_pipeline().plan.safe_keepout, _pipeline().scenario.keepout_delta],
    ),
    (
        "docs/pipeline.md",
        r"\| `\[evaluate\]` \|[^\n]*\| `(\"\w+\")`, (\d+), (\d+), (\d+), (\d+), (\d+), (\d+) \|",
        _pipeline_values(
            "evaluate",
            *("mode", "envelope_rollouts", "loop_envelope_rollouts", "perception_rollouts"),
            *("seed", "shard_size", "chunk_size"),
        ),
    ),
    ("docs/pipeline.md", r"\| `\[report\]` \| `dpi` \| (\d+) \|", lambda: [_pipeline().report.dpi]),
    ("docs/planner.md", r"poles `([\d.]+) \.\. ([\d.]+)`", _poles),
    ("docs/rendezvous.md", r"default poles ([\d.]+)-([\d.]+),", _poles),
    (
        "docs/planner.md",
        r"solve_with_fallback\(problem, what\) -> \((\w+), (\w+), (\w+)\)",
        _solve_with_fallback,
    ),
    (
        "docs/planner.md",
        r"Scenario \(defaults\): `T = (\d+)`, `dt = ([\d.]+) s`",
        lambda: [
            _cfg("planner.dubins_scenario", "DubinsScenario")().T,
            _cfg("planner.dubins_scenario", "DubinsScenario")().dt,
        ],
    ),
    (
        "README.md",
        r"bound `gamma` \(default ([\d ]+);",
        lambda: [
            " ".join(f"{g:g}" for g in _cfg("eatraj.plans.dubins", "DubinsPlanConfig")().gamma)
        ],
    ),
    (
        "README.md",
        r"Luenberger-observer Monte Carlo \(default\s+([\d,]+) roll-outs",
        lambda: [_cfg("eatraj.plans.dubins", "DubinsPlanConfig")().rollouts],
    ),
    (
        "README.md",
        r"`lambda_obs` \(default ([\d ]+)\)",
        lambda: [
            " ".join(
                f"{v:g}"
                for v in _cfg("eatraj.plans.rendezvous", "RendezvousPlanConfig")().lambda_obs
            )
        ],
    ),
    (
        "README.md",
        r"observer Monte Carlo\s+\(default ([\d,]+) roll-outs\)",
        lambda: [_cfg("eatraj.plans.rendezvous", "RendezvousPlanConfig")().rollouts],
    ),
]
"""(doc, regular expression, the code's values for its groups, in order)."""


def _documented(group: str) -> Any:
    """A matched group as a value; a sweep (``0 5 10``) or a name stays text."""
    if re.fullmatch(r"\d+( \d+)+", group):
        return group
    try:
        return _value(group)
    except ValueError:
        return group


@pytest.mark.parametrize(("doc", "pattern", "actual"), PROSE, ids=[p[1][:40] for p in PROSE])
def test_prose_defaults_match_the_code(
    doc: str, pattern: str, actual: Callable[[], list[Any]]
) -> None:
    match = re.search(pattern, (ROOT / doc).read_text())
    assert match, f"{doc}: the statement {pattern!r} is gone; update this test with the docs"
    for group, value in zip(match.groups(), actual(), strict=True):
        assert _same(_documented(group), value), f"{doc}: documented {group}, code {value!r}"


def test_btr_settings_in_the_planner_docs() -> None:
    from planner.btr import BTRSettings

    documented = _btr_settings_in_docs()
    assert documented == {
        f.name: getattr(BTRSettings(), f.name) for f in dataclasses.fields(BTRSettings)
    }


def test_envelope_fit_help_states_the_dataclass_defaults(capsys: pytest.CaptureFixture) -> None:
    from eatraj.cli import main
    from eatraj.commands.envelope import FIT_FLAGS, EnvelopeFitConfig
    from eatraj.job_options import default_text

    try:
        assert main(["envelope", "fit", "--help"]) == 0
    except SystemExit as exc:  # argparse's own exit after --help
        assert exc.code == 0
    text = " ".join(capsys.readouterr().out.split())
    defaults = EnvelopeFitConfig()
    for name, _, _ in FIT_FLAGS:
        flag = "--estimator" if name == "estimators" else "--" + name.replace("_", "-")
        after = text[re.search(rf" {flag}[ ,]", text).start() :]
        stated = re.search(r"\(default: ([^)]*)\)", after).group(1)
        assert stated == default_text(getattr(defaults, name)), flag
