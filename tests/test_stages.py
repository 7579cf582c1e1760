"""Resumable stage chains and the two-format report."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402

from eatraj.stages import Stage, StageError, run_chain  # noqa: E402
from report.document import Report  # noqa: E402


@dataclass(frozen=True)
class _Cfg:
    value: int = 1


def _chain(calls: list[str], a: int = 1, b: int = 2, fail: bool = False) -> list[Stage]:
    def first(stage_dir: Path, results: dict) -> dict:
        calls.append("first")
        (stage_dir / "data.txt").write_text(str(a))
        return {"a": a}

    def second(stage_dir: Path, results: dict) -> dict:
        calls.append("second")
        if fail:
            raise ValueError("bad input here")
        return {"sum": results["first"]["a"] + b}

    return [Stage("first", _Cfg(a), first), Stage("second", _Cfg(b), second)]


def test_chain_skips_resumes_and_reruns(tmp_path: Path) -> None:
    calls: list[str] = []
    rec = run_chain(_chain(calls), tmp_path)
    assert rec["second"]["summary"] == {"sum": 3} and calls == ["first", "second"]
    rec = run_chain(_chain(calls), tmp_path)
    assert calls == ["first", "second"] and rec["second"]["skipped"]
    run_chain(_chain(calls, b=5), tmp_path)
    assert calls[2:] == ["second"]
    run_chain(_chain(calls, a=7, b=5), tmp_path)
    assert calls[3:] == ["first", "second"]
    run_chain(_chain(calls, a=7, b=5), tmp_path, from_stage="second")
    assert calls[5:] == ["second"]
    with pytest.raises(ValueError, match="unknown stage 'third'"):
        run_chain(_chain(calls), tmp_path, from_stage="third")


def test_failed_stage_names_itself_and_keeps_earlier_outputs(tmp_path: Path) -> None:
    calls: list[str] = []
    run_chain(_chain(calls), tmp_path)
    with pytest.raises(StageError, match="^stage second: bad input here$"):
        run_chain(_chain(calls, b=9, fail=True), tmp_path)
    assert (tmp_path / "first" / "data.txt").read_text() == "1"
    assert (tmp_path / "first" / "stage.json").exists()
    assert not (tmp_path / "second" / "stage.json").exists()


def test_report_markdown_and_self_contained_html(tmp_path: Path) -> None:
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    fig.savefig(tmp_path / "fig.png")
    plt.close(fig)
    report = Report("Title")
    report.heading("Results")
    report.paragraph("Numbers <measured>.")
    report.table(["lambda_obs", "error"], [[0, 1.23456], [3, float("nan")]])
    report.figure(tmp_path / "fig.png", "A line")
    md = report.markdown()
    assert "| 0 | 1.235 |" in md and "| 3 | n/a |" in md and "![A line](fig.png)" in md
    page = report.html()
    assert "data:image/png;base64," in page and "&lt;measured&gt;" in page
    assert "fig.png" not in page


def test_only_recorded_outputs_are_removed_and_damaged_ones_rerun(tmp_path: Path) -> None:
    calls: list[str] = []

    def writer(names: list[str]) -> Stage:
        def run(stage_dir: Path, results: dict) -> dict:
            calls.append(",".join(names))
            for name in names:
                (stage_dir / name).parent.mkdir(parents=True, exist_ok=True)
                (stage_dir / name).write_text(name)
            return {}

        return Stage("only", _Cfg(len(names)), run)

    run_chain([writer(["a.txt", "sub/b.txt"])], tmp_path)
    (tmp_path / "only" / "user.txt").write_text("mine")
    (tmp_path / "only" / "sub" / "user.txt").write_text("mine too")
    run_chain([writer(["c.txt"])], tmp_path)  # a changed config writes other files
    names = {p.relative_to(tmp_path / "only").as_posix() for p in (tmp_path / "only").rglob("*")}
    assert names == {"c.txt", "user.txt", "sub", "sub/user.txt", "stage.json"}
    run_chain([writer(["c.txt"])], tmp_path)
    assert calls == ["a.txt,sub/b.txt", "c.txt"]  # intact: skipped
    (tmp_path / "only" / "c.txt").write_text("damaged")
    run_chain([writer(["c.txt"])], tmp_path)
    assert calls[-1] == "c.txt" and (tmp_path / "only" / "c.txt").read_text() == "c.txt"


def test_a_linked_stage_directory_is_refused(tmp_path: Path) -> None:
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "first").symlink_to(elsewhere, target_is_directory=True)
    with pytest.raises(ValueError, match="is a symbolic link"):
        run_chain(_chain([]), tmp_path / "out")
    assert list(elsewhere.iterdir()) == []


def test_a_stale_output_that_a_user_replaced_is_kept(tmp_path: Path) -> None:
    def writer(names: list[str]) -> Stage:
        def run(stage_dir: Path, results: dict) -> dict:
            for name in names:
                (stage_dir / name).write_text(name)
            return {}

        return Stage("only", _Cfg(len(names)), run)

    run_chain([writer(["a.txt", "b.txt"])], tmp_path)
    (tmp_path / "only" / "a.txt").write_text("the user's own notes")
    run_chain([writer(["c.txt"])], tmp_path)  # a.txt and b.txt are stale now
    assert (tmp_path / "only" / "a.txt").read_text() == "the user's own notes"
    assert not (tmp_path / "only" / "b.txt").exists()
