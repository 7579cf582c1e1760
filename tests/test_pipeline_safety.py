"""`eatraj pipeline` never deletes what is not its own (issue 14): user files inside and outside
--out survive, links are refused, a second run into the same --out is refused, summary.json
survives a failed check, damaged outputs are re-made, killed writers' staging folders go; and
a new stage is one module and one list entry."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from _tiny_data import error_line

from eatraj.cli import main
from eatraj.pipeline import STAGES
from render.manifest import directory_lock
from render.outputs import RunWriter, remove_dead_staging

TINY = Path(__file__).resolve().parents[1] / "data" / "configs" / "pipeline_tiny.toml"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("safety") / "run"
    assert main(["pipeline", "--config", str(TINY), "--out", str(out)]) == 0
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and not p.is_symlink()
    }


def _refused(
    capsys: pytest.CaptureFixture, message: str, config: Path, out: Path, *argv: str
) -> None:
    """``eatraj pipeline --config CONFIG --out OUT ARGV`` exits 1 with one error line that
    says ``message`` (:func:`_tiny_data.error_line`)."""
    line = error_line(["pipeline", "--config", config, "--out", out, *argv], capsys)
    assert message in line, line


@pytest.fixture
def out(tiny_run: Path, tmp_path: Path) -> Path:
    """A copy of the tiny run, for a test to damage."""
    copy = tmp_path / "run"
    shutil.copytree(tiny_run, copy)
    return copy


def test_user_files_inside_and_outside_out_survive_a_rerun(out: Path, tmp_path: Path) -> None:
    mine = {f"{stage}/my_notes.md": f"notes on {stage}" for stage in STAGES}
    mine |= {"report/drafts/figure.txt": "draft", "my_top_level.txt": "mine"}
    for rel, text in mine.items():
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        (out / rel).write_text(text)
    outside = tmp_path / "outside.txt"
    outside.write_text("outside")
    (out / "report" / "link_to_outside.txt").symlink_to(outside)
    recorded = json.loads((out / "envelope" / "stage.json").read_text())["outputs"]
    assert "envelope.json" in recorded and "fit-quantile.png" in recorded
    cfg = tmp_path / "nofig.toml"
    cfg.write_text(TINY.read_text().replace("[envelope]\n", "[envelope]\nfigures = false\n"))
    assert main(["pipeline", "--config", str(cfg), "--out", str(out), "--from", "envelope"]) == 0
    assert {rel: (out / rel).read_text() for rel in mine} == mine
    assert outside.read_text() == "outside"
    assert (out / "report" / "link_to_outside.txt").is_symlink()
    # the figure the earlier run recorded and this one did not write is removed, nothing else
    assert not (out / "envelope" / "fit-quantile.png").exists()
    assert (out / "envelope" / "envelope.json").is_file()


def test_a_linked_stage_directory_or_out_is_refused(
    out: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    elsewhere = tmp_path / "elsewhere"
    shutil.move(out / "report", elsewhere)
    (elsewhere / "precious.txt").write_text("keep me")
    (out / "report").symlink_to(elsewhere, target_is_directory=True)
    before, outside = _files(out), _files(elsewhere)
    _refused(capsys, "is a symbolic link", TINY, out, "--from", "report")
    assert _files(out) == before and _files(elsewhere) == outside
    link = tmp_path / "link"
    link.symlink_to(out, target_is_directory=True)
    _refused(capsys, "is a symbolic link", TINY, link)
    assert _files(out) == before


def test_a_second_pipeline_into_the_same_out_is_refused(
    out: Path, capsys: pytest.CaptureFixture
) -> None:
    before = _files(out)
    with directory_lock(out):  # what a running pipeline holds
        _refused(capsys, "is in use by another job", TINY, out)
    assert _files(out) == before  # nothing lost, summary.json included
    assert main(["pipeline", "--config", str(TINY), "--out", str(out)]) == 0  # lock released


def test_two_concurrent_pipelines_one_refused_nothing_lost(tiny_run: Path, out: Path) -> None:
    (out / "report" / "my_notes.md").write_text("mine")
    argv = [sys.executable, "-m", "eatraj.cli", "pipeline", "--config", str(TINY)]
    argv += ["--out", str(out), "--from", "evaluate"]
    first = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
    second = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
    codes = sorted([first.wait(timeout=600), second.wait(timeout=600)])
    errors = first.stderr.read() + second.stderr.read()
    if codes == [0, 1]:  # they overlapped: one ran, one was refused with one line
        refused = [line for line in errors.splitlines() if "error:" in line]
        assert len(refused) == 1 and "is in use by another job" in refused[0]
    else:  # one ended before the other started: both ran
        assert codes == [0, 0], errors
    assert (out / "report" / "my_notes.md").read_text() == "mine"
    summary = json.loads((out / "summary.json").read_text())
    assert (
        summary["per_lambda_obs"]
        == json.loads((tiny_run / "summary.json").read_text())["per_lambda_obs"]
    )


def test_summary_survives_a_failed_check(
    out: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    before = _files(out)
    cfg = tmp_path / "nomodel.toml"
    cfg.write_text(f'model = "{tmp_path / "missing.safetensors"}"\n' + TINY.read_text())
    _refused(capsys, "missing.safetensors", cfg, out)
    assert _files(out) == before


def test_a_damaged_measure_shard_is_re_measured(
    tiny_run: Path, out: Path, caplog: pytest.LogCaptureFixture
) -> None:
    (shard,) = list((out / "measure").glob("dataset-*/shard-00000.parquet"))
    good = shard.read_bytes()
    data = bytearray(good)
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    with caplog.at_level("WARNING", logger="eatraj.stages"):
        assert main(["pipeline", "--config", str(TINY), "--out", str(out)]) == 0
    lines = [r.getMessage() for r in caplog.records if "missing or damaged" in r.getMessage()]
    assert len(lines) == 1 and "shard-00000.parquet" in lines[0] and "rerunning measure" in lines[0]
    summary = json.loads((out / "summary.json").read_text())
    assert not any(s["skipped"] for s in summary["stages"].values())
    assert shard.read_bytes() == good  # re-made, the same seeds give the same bytes
    tiny = json.loads((tiny_run / "summary.json").read_text())
    assert summary["per_lambda_obs"] == tiny["per_lambda_obs"]


def test_a_killed_writers_staging_folder_is_cleaned_by_the_next(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    code = (
        "import os, signal, sys\n"
        "from pathlib import Path\n"
        "from render.outputs import RunWriter\n"
        "with RunWriter(Path(sys.argv[1])) as run:\n"
        "    run.write_text('half.txt', 'partial')\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code, str(out)], check=False)
    assert proc.returncode == -signal.SIGKILL
    (left,) = list(out.glob(".staging-*"))
    not_ours = [out / ".staging-notes", out / ".staging-12-abc.txt"]
    not_ours[0].mkdir()
    not_ours[1].write_text("a file, not a staging folder")
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "keep.txt").write_text("keep")
    dead_pid = left.name.split("-")[1]
    (out / f".staging-{dead_pid}-link").symlink_to(outside, target_is_directory=True)
    live = out / f".staging-{os.getpid()}-live"
    live.mkdir()
    with RunWriter(out) as run:
        run.write_text("result.txt", "done")
    assert not left.exists() and (out / "result.txt").read_text() == "done"
    assert all(p.exists() for p in not_ours) and live.is_dir()
    assert (outside / "keep.txt").read_text() == "keep"
    assert remove_dead_staging(out) == []


HELLO = '''"""Pipeline stage ``hello``: counts the plans (a test of how a stage is added)."""

from eatraj.stages import Stage
from render.outputs import RunWriter


def stage(ctx):
    def run(stage_dir, results):
        n = len(results["plan"]["plans"])
        with RunWriter(stage_dir) as writer:
            writer.write_text("hello.txt", f"{n} plans")
        return {"plans": n}

    return Stage("hello", ctx.cfg.report, run)
'''


def test_a_new_stage_is_one_module_and_one_list_entry(
    out: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """docs/pipeline.md, "Adding a stage": write ``eatraj/pipeline/<name>.py`` with
    ``stage(ctx)`` and add the name to ``STAGES``; nothing else changes."""
    import eatraj.pipeline

    package = tmp_path / "plugin"
    package.mkdir()
    (package / "hello.py").write_text(HELLO)
    monkeypatch.setattr(eatraj.pipeline, "__path__", [*eatraj.pipeline.__path__, str(package)])
    monkeypatch.setattr(eatraj.pipeline, "STAGES", [*STAGES[:-1], "hello", STAGES[-1]])
    monkeypatch.delitem(sys.modules, "eatraj.pipeline.hello", raising=False)
    assert main(["pipeline", "--config", str(TINY), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary["stages"]) == [*STAGES[:-1], "hello", STAGES[-1]]
    ran = [name for name, s in summary["stages"].items() if not s["skipped"]]
    assert ran == ["hello", "report"]  # the earlier stages are reused, the report follows
    assert (out / "hello" / "hello.txt").read_text() == "4 plans"
    assert "| hello |" in (out / "report" / "report.md").read_text()  # stage times table


@pytest.mark.parametrize("kind", ["another command's", "link", "damaged"])
def test_a_summary_json_the_pipeline_did_not_write_is_refused_and_kept(
    kind: str, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "run"
    out.mkdir()
    target = tmp_path / "elsewhere.json"
    target.write_text('{"command": "plan rendezvous"}\n')
    summary = out / "summary.json"
    if kind == "link":
        summary.symlink_to(target)
    else:
        summary.write_text(target.read_text() if kind == "another command's" else '{"stag')
    before = summary.read_bytes() if kind != "link" else None
    _refused(capsys, "summary.json there is not a pipeline run's summary", TINY, out)
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]
    if kind == "link":
        assert summary.is_symlink() and target.read_text() == '{"command": "plan rendezvous"}\n'
    else:
        assert summary.read_bytes() == before


def test_the_previous_runs_summary_is_replaced(out: Path, capsys) -> None:
    first = json.loads((out / "summary.json").read_text())
    assert main(["pipeline", "--config", str(TINY), "--out", str(out)]) == 0
    again = json.loads((out / "summary.json").read_text())
    assert again["per_lambda_obs"] == first["per_lambda_obs"]
    assert all(s["skipped"] for s in again["stages"].values())
