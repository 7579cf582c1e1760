"""Records the program writes and reads back carry a checksum that is verified: JSON records
(:mod:`render.checked_records`: stage markers, the pipeline's summary, a build's ``done.json`` and
``build.json``) and training checkpoints. One flipped byte or one edited value in each is caught,
and the file is left as it was."""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from eatraj.pipeline.chain import REPORT_FILES, SUMMARY, check_summary
from eatraj.stages import MARKER, Stage, read_marker, run_chain
from perception.build_timing import BuildTiming
from perception.curriculum import (
    Curriculum,
    PhaseRun,
    _phase_done,
    _phase_stage,
    build_summary,
    check_run_dir,
)
from perception.network import KeypointNet
from perception.train import CHECKSUM, _load_checkpoint, _save_checkpoint
from render.checked_records import CHECKSUM as RECORD_CHECKSUM
from render.checked_records import (
    UncheckedRecord,
    checked_json,
    read_checked_json,
    write_checked_json,
)


def _flip_byte(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x01
    path.write_bytes(bytes(data))


def _edit_value(path: Path, change: dict[str, Any]) -> None:
    """Rewrite the JSON record ``path`` with ``change`` applied, its recorded checksum kept."""
    data = json.loads(path.read_text())
    path.write_text(json.dumps({**data, **change}))


def _strip_checksum(path: Path) -> None:
    """Make ``path`` a record as written before records carried a checksum."""
    data = json.loads(path.read_text())
    del data[RECORD_CHECKSUM]
    path.write_text(json.dumps(data))


def _refusal(path: Path, text: str, damage: Callable[[], Any], call: Callable[[], Any]) -> str:
    """Write ``text`` to ``path``, ``damage()`` it, assert that ``call()`` raises a
    ``ValueError`` and leaves the file (or link) as it was; return the message."""
    path.unlink()
    path.write_text(text)
    damage()
    before = path.readlink() if path.is_symlink() else path.read_bytes()
    with pytest.raises(ValueError) as caught:
        call()
    assert (path.readlink() if path.is_symlink() else path.read_bytes()) == before
    return str(caught.value)


def test_a_record_reads_back_verified_and_any_change_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "r.json"
    write_checked_json(path, {"a": np.float64(1.5), "b": [1, float("nan")], "c": {"d": "é"}})
    assert read_checked_json(path) == {"a": 1.5, "b": [1, None], "c": {"d": "é"}}
    assert not list(tmp_path.glob(".tmp-*"))
    text = path.read_text()
    _flip_byte(path, text.index("1.5"))  # "1.5" -> "0.5"
    with pytest.raises(ValueError, match=r"r\.json is damaged"):
        read_checked_json(path)
    path.write_text(text)
    _edit_value(path, {"a": 2.5})
    with pytest.raises(ValueError, match=r"r\.json is damaged"):
        read_checked_json(path)
    path.write_text(text)
    _strip_checksum(path)
    with pytest.raises(UncheckedRecord, match="carries no record_sha256") as caught:
        read_checked_json(path)
    assert caught.value.record["a"] == 1.5
    path.write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match="is not valid JSON"):
        read_checked_json(path)
    path.write_text("[1, 2]")
    with pytest.raises(ValueError, match="is not a JSON object"):
        read_checked_json(path)
    link = tmp_path / "link.json"
    (tmp_path / "real.json").write_text(checked_json({"a": 1}))
    link.symlink_to(tmp_path / "real.json")
    with pytest.raises(ValueError, match="is a symbolic link"):
        read_checked_json(link)
    assert (tmp_path / "real.json").read_text() == checked_json({"a": 1})
    with pytest.raises(ValueError, match="is missing"):
        read_checked_json(tmp_path / "none.json")
    with pytest.raises(ValueError, match="not a regular file"):
        read_checked_json(tmp_path)
    os.mkfifo(tmp_path / "fifo")  # opened without blocking, refused for what it is
    with pytest.raises(ValueError, match="not a regular file"):
        read_checked_json(tmp_path / "fifo")
    # The checksum covers the parsed content: the same record laid out otherwise still reads.
    data = json.loads(text)
    path.write_text(json.dumps(dict(reversed(list(data.items())))))
    assert read_checked_json(path)["a"] == 1.5
    # A reader of earlier run directories takes a record without a checksum as it stands.
    path.write_text(text)
    _strip_checksum(path)
    assert read_checked_json(path, accept_unchecked=True)["a"] == 1.5
    path.write_text(text)
    _edit_value(path, {"a": 2.5})
    with pytest.raises(ValueError, match="is damaged"):
        read_checked_json(path, accept_unchecked=True)


def test_a_record_that_holds_the_checksum_key_is_not_written(tmp_path: Path) -> None:
    for write in (checked_json, lambda d: write_checked_json(tmp_path / "r.json", d)):
        with pytest.raises(ValueError, match="holds the key 'record_sha256'"):
            write({"a": 1, RECORD_CHECKSUM: "0" * 64})
    assert not list(tmp_path.iterdir())
    write_checked_json(tmp_path / "r.json", {"a": {RECORD_CHECKSUM: 1}})  # only the top level
    assert read_checked_json(tmp_path / "r.json") == {"a": {RECORD_CHECKSUM: 1}}


@dataclass(frozen=True)
class _Cfg:
    value: int = 1


def _writer(calls: list[str], names: list[str]) -> Stage:
    def run(stage_dir: Path, results: dict) -> dict:
        calls.append(",".join(names))
        for name in names:
            (stage_dir / name).write_text(name)
        return {"files": len(names)}

    return Stage("only", _Cfg(len(names)), run)


@pytest.mark.parametrize(
    "damage",
    [
        lambda p: _flip_byte(p, p.read_text().index('"files": 1') + 9),
        lambda p: _edit_value(p, {"summary": {"files": 7}}),
        _strip_checksum,
        lambda p: p.write_text(p.read_text()[:20]),
    ],
    ids=["flipped byte", "edited summary", "no checksum", "truncated"],
)
def test_a_stage_marker_that_cannot_be_trusted_reruns_its_stage(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, damage: Any
) -> None:
    calls: list[str] = []
    rec = run_chain([_writer(calls, ["a.txt"])], tmp_path)
    marker = tmp_path / "only" / MARKER
    assert read_marker(tmp_path / "only") == {
        k: v for k, v in rec["only"].items() if k != "skipped"
    }
    (tmp_path / "only" / "user.txt").write_text("mine")
    damage(marker)
    with pytest.raises(ValueError, match="stage.json"):
        read_marker(tmp_path / "only")
    with caplog.at_level(logging.WARNING, logger="eatraj.stages"):
        rec = run_chain([_writer(calls, ["a.txt"])], tmp_path)
    assert calls == ["a.txt", "a.txt"] and not rec["only"]["skipped"]
    assert rec["only"]["summary"] == {"files": 1}
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and str(marker) in warnings[0] and "rerunning only" in warnings[0]
    assert (tmp_path / "only" / "user.txt").read_text() == "mine"
    assert read_marker(tmp_path / "only")["summary"] == {"files": 1}  # rewritten, intact


def test_a_stage_marker_that_is_a_link_is_refused_before_anything_is_written(
    tmp_path: Path,
) -> None:
    calls: list[str] = []
    out = tmp_path / "out"
    run_chain([_writer(calls, ["a.txt"])], out)
    marker = out / "only" / MARKER
    elsewhere = tmp_path / "elsewhere.json"
    elsewhere.write_bytes(marker.read_bytes())  # an intact record: refused for being a link
    marker.unlink()
    marker.symlink_to(elsewhere)
    before = {p: p.read_bytes() for p in (out / "only").iterdir() if not p.is_symlink()}
    with pytest.raises(ValueError) as caught:
        run_chain([_writer(calls, ["b.txt"])], out)
    message = str(caught.value)
    assert "\n" not in message and f"{marker} is a symbolic link" in message
    assert "remove the link or use another --out" in message
    assert calls == ["a.txt"] and marker.is_symlink() and marker.readlink() == elsewhere
    assert {p: p.read_bytes() for p in (out / "only").iterdir() if not p.is_symlink()} == before
    assert json.loads(elsewhere.read_text())["summary"] == {"files": 1}


def test_damaged_markers_of_stages_that_rerun_anyway_warn_once(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    calls: list[str] = []
    chain = [_writer(calls, ["a.txt"]), Stage("second", _Cfg(), lambda d, r: {"b": 2})]
    run_chain(chain, tmp_path)
    for stage in ("only", "second"):
        _strip_checksum(tmp_path / stage / MARKER)
    with caplog.at_level(logging.WARNING, logger="eatraj.stages"):
        rec = run_chain(chain, tmp_path)
    assert not rec["only"]["skipped"] and not rec["second"]["skipped"]
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and str(tmp_path / "only" / MARKER) in warnings[0], warnings


def test_the_outputs_of_a_damaged_marker_are_not_removed(tmp_path: Path) -> None:
    """Stale outputs are removed only as an intact marker records them."""
    calls: list[str] = []
    run_chain([_writer(calls, ["a.txt", "b.txt"])], tmp_path)
    _edit_value(tmp_path / "only" / MARKER, {"seconds": 0.0})
    run_chain([_writer(calls, ["c.txt"])], tmp_path)
    assert sorted(p.name for p in (tmp_path / "only").iterdir()) == [
        "a.txt",
        "b.txt",
        "c.txt",
        MARKER,
    ]
    run_chain([_writer(calls, ["d.txt", "e.txt"])], tmp_path)  # the intact marker has c.txt
    assert not (tmp_path / "only" / "c.txt").exists()
    assert (tmp_path / "only" / "a.txt").is_file() and (tmp_path / "only" / "b.txt").is_file()


def test_a_pipeline_summary_intact_or_of_an_earlier_version_counts_as_the_pipelines(
    tmp_path: Path,
) -> None:
    path = tmp_path / SUMMARY
    path.write_text(checked_json({"report": REPORT_FILES, "total_seconds": 1.0}))
    check_summary(tmp_path)
    text = path.read_text()
    # Written before summaries carried a checksum: known by its report entry, as then.
    _strip_checksum(path)
    check_summary(tmp_path)
    elsewhere = tmp_path / "elsewhere.json"
    elsewhere.write_text(text)
    damages = [
        lambda: _edit_value(path, {"total_seconds": 2.0}),
        lambda: _flip_byte(path, text.index("1.0")),
        lambda: path.write_text(json.dumps({"report": {"markdown": "x.md"}})),  # another's
        lambda: path.write_text(text[:30]),
        lambda: (path.unlink(), path.symlink_to(elsewhere)),
    ]
    for damage in damages:
        message = _refusal(path, text, damage, lambda: check_summary(tmp_path))
        assert (
            "\n" not in message and "summary.json there is not a pipeline run's summary" in message
        )
        assert "a link or a damaged file" in message
    assert elsewhere.read_text() == text


class _Commands:
    def __init__(self) -> None:
        self.calls: list[str] = []

    def render(self, cfg: Any, out: Path) -> None:
        self.calls.append("render")

    def train(self, cfg: Any, out: Path) -> None:
        self.calls.append("train")

    def evaluate(self, cfg: Any, out: Path) -> None:
        self.calls.append("eval")


def test_a_done_json_that_cannot_be_trusted_is_refused_and_kept(tmp_path: Path) -> None:
    phase = PhaseRun("a", tmp_path / "a", None, None, 10, "key-a")
    commands = _Commands()
    assert not _phase_done(phase)
    _phase_stage(phase, "train", commands, False)
    done = phase.dir / "done.json"
    assert read_checked_json(done) == {"hash": "key-a", "phase": "a"}
    assert _phase_done(phase)
    _phase_stage(phase, "render", commands, True)
    assert commands.calls == ["train"]
    text = done.read_text()
    elsewhere = tmp_path / "elsewhere.json"
    elsewhere.write_text(text)
    damages = [
        (lambda: _flip_byte(done, text.index("key-a") + 4), "is damaged"),
        (lambda: _edit_value(done, {"hash": "key-b"}), "is damaged"),
        (lambda: done.write_text(text[:10]), "is not valid JSON"),
        (lambda: done.write_text("[]"), "is not a JSON object"),
        (lambda: (done.unlink(), done.symlink_to(elsewhere)), "is a symbolic link"),
    ]
    for damage, what in damages:
        message = _refusal(done, text, damage, lambda: _phase_done(phase))
        assert "\n" not in message and message.startswith(f"{done} {what}"), message
        assert message.endswith("; delete it to run phase a again, or use another --out")
    assert elsewhere.read_text() == text
    # The last phase of a build that evaluates: its eval is bound to the model a rerun replaces.
    with pytest.raises(ValueError) as caught:
        _phase_done(phase, tmp_path / "eval")
    assert str(caught.value).endswith(
        f"; delete it and {tmp_path / 'eval'} to run phase a and the eval again, or use "
        "another --out"
    )
    # Written before done.json carried a checksum: it counts only with the phase's key itself.
    done.unlink()
    done.write_text(text)
    _strip_checksum(done)
    assert _phase_done(phase)
    done.write_text(json.dumps({"hash": "key-b", "phase": "a"}))
    assert not _phase_done(phase)


def test_a_damaged_build_json_is_refused_and_kept(tmp_path: Path) -> None:
    record = tmp_path / "build.json"
    write_checked_json(record, {"format": "eatraj-build/1", "config_hash": "abc", "config": {}})
    check_run_dir(tmp_path, "abc")
    with pytest.raises(ValueError, match="holds another build"):
        check_run_dir(tmp_path, "def")
    text = record.read_text()
    for damage in (
        lambda: _edit_value(record, {"config": {"epochs": 3}}),
        lambda: _flip_byte(record, text.index('"abc"') + 1),
    ):
        record.write_text(text)
        damage()
        before = record.read_bytes()
        with pytest.raises(ValueError) as caught:
            check_run_dir(tmp_path, "abc")
        message = str(caught.value)
        assert "\n" not in message and str(record) in message and "is damaged" in message
        assert "use another --out" in message and record.read_bytes() == before
    # A link to an intact record of this very build: refused for being a link (a folder with
    # a build.json is not "holding other files", so only this check catches it).
    elsewhere = tmp_path.parent / f"{tmp_path.name}-elsewhere.json"
    elsewhere.write_text(text)
    record.unlink()
    record.symlink_to(elsewhere)
    with pytest.raises(ValueError) as caught:
        check_run_dir(tmp_path, "abc")
    message = str(caught.value)
    assert "\n" not in message and message.startswith(f"{record} is a symbolic link")
    assert message.endswith("the build it records is unknown: use another --out")
    assert record.readlink() == elsewhere and elsewhere.read_text() == text
    # Written before build.json carried a checksum: this build's hash alone is taken as its.
    record.unlink()
    record.write_text(text)
    _strip_checksum(record)
    check_run_dir(tmp_path, "abc")
    with pytest.raises(ValueError, match="holds another build"):
        check_run_dir(tmp_path, "def")


def _net_and_optimizer() -> tuple[KeypointNet, torch.optim.Adam]:
    torch.manual_seed(0)
    net = KeypointNet(3)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    for p in net.parameters():
        p.grad = torch.ones_like(p)
    opt.step()
    return net, opt


def _fresh() -> tuple[KeypointNet, torch.optim.Adam]:
    torch.manual_seed(1)
    net = KeypointNet(3)
    return net, torch.optim.Adam(net.parameters(), lr=1e-3)


def test_a_checkpoint_is_verified_and_a_damaged_one_refused_and_kept(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "checkpoint.safetensors"
    net, opt = _net_and_optimizer()
    history = [{"epoch": 1, "train_loss": 0.5}]
    _save_checkpoint(path, net, opt, 1, history, "digest")
    restored, restored_opt = _fresh()
    assert _load_checkpoint(path, restored, restored_opt, "digest") == (1, history)
    for (name, a), b in zip(net.state_dict().items(), restored.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    good = path.read_bytes()
    header = 8 + int.from_bytes(good[:8], "little")
    meta_at = good.index(b'"epoch":"1"') + len(b'"epoch":"')
    for offset in (header + 3, len(good) - 1, meta_at):  # tensor bytes; the epoch "1" -> "0"
        path.write_bytes(good)
        _flip_byte(path, offset)
        damaged = path.read_bytes()
        with pytest.raises(ValueError) as caught:
            _load_checkpoint(path, *_fresh(), "digest")
        message = str(caught.value)
        assert "\n" not in message and f"checkpoint {path} is damaged" in message
        assert "remove it" in message and "use another --out" in message
        assert path.read_bytes() == damaged
    # Written before checkpoints carried a checksum: resumed from, with one warning.
    path.write_bytes(good)
    with safe_open(str(path), framework="pt") as fh:
        tensors, meta = {k: fh.get_tensor(k) for k in fh.keys()}, dict(fh.metadata())
    del meta[CHECKSUM]
    save_file(tensors, str(path), metadata=meta)
    with caplog.at_level(logging.WARNING, logger="perception.train"):
        assert _load_checkpoint(path, *_fresh(), "digest") == (1, history)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and str(path) in warnings[0] and "no checksum" in warnings[0]
    with pytest.raises(ValueError, match="different configuration"):
        _load_checkpoint(path, *_fresh(), "other")


@pytest.mark.slow
def test_an_earlier_builds_run_directory_resumes_and_a_damaged_done_json_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from test_build import TINY

    from eatraj.cli import main

    config = tmp_path / "build.toml"
    config.write_text(TINY)
    out = tmp_path / "run"
    argv = ["perception", "build", "--config", str(config), "--out", str(out)]
    assert main(argv) == 0
    # As an earlier version wrote them: no checksums in build.json, done.json, checkpoints.
    for record in [out / "build.json", *out.glob("phases/*/done.json")]:
        _strip_checksum(record)
    for checkpoint in out.glob("phases/*/train/checkpoint.safetensors"):
        with safe_open(str(checkpoint), framework="pt") as fh:
            tensors, meta = {k: fh.get_tensor(k) for k in fh.keys()}, dict(fh.metadata())
        del meta[CHECKSUM]
        save_file(tensors, str(checkpoint), metadata=meta)
    models = sorted(out.glob("phases/*/train/model.safetensors")) + [out / "model.safetensors"]
    stamps = [m.stat().st_mtime_ns for m in models]
    capsys.readouterr()
    assert main(argv) == 0
    assert [m.stat().st_mtime_ns for m in models] == stamps  # both phases done: nothing rerun
    assert "warning" not in capsys.readouterr().err
    assert read_checked_json(out / "build.json")["config_hash"]  # rewritten with its checksum
    # The last phase's done.json damaged: rerunning the phase would rewrite the build's model,
    # which its eval's measurement job would then refuse on every later run. Refused instead.
    done = out / "phases" / "b" / "done.json"
    write_checked_json(done, json.loads(done.read_text()))
    _edit_value(done, {"phase": "x"})
    damaged = done.read_bytes()
    assert main(argv) == 1
    err = capsys.readouterr().err.splitlines()
    assert err == [
        f"eatraj perception build: error: {done} is damaged (its content does not match its "
        f"record_sha256); delete it and {out / 'eval'} to run phase b and the eval again, or use "
        "another --out"
    ]
    assert done.read_bytes() == damaged
    assert [m.stat().st_mtime_ns for m in models] == stamps
    # Put back as it was, the build resumes with nothing to redo: the build is not lost.
    body = {k: v for k, v in json.loads(damaged).items() if k != RECORD_CHECKSUM}
    write_checked_json(done, {**body, "phase": "b"})
    assert main(argv) == 0
    assert [m.stat().st_mtime_ns for m in models] == stamps
    assert "error" not in capsys.readouterr().err
    # A damaged done.json of the first phase: the message names that phase only.
    first = out / "phases" / "a" / "done.json"
    write_checked_json(first, json.loads(first.read_text()))  # still as the earlier version's
    _edit_value(first, {"phase": "x"})
    assert main(argv) == 1
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].endswith(
        f"{first} is damaged (its content does not match its record_sha256); delete it to run "
        "phase a again, or use another --out"
    ), err


def test_a_builds_eval_summary_is_read_verified(tmp_path: Path) -> None:
    plan = Curriculum([], object(), [9101], 0, [])
    target = SimpleNamespace(name="t", sha256="0", keypoints_chosen=False)
    path = tmp_path / "eval" / "summary.json"
    path.parent.mkdir()
    record = {"well_lit": {"n": 3}, "poorly_lit": None, "targets": {}, "eval_set": {"rows": 3}}

    def evaluation() -> dict | None:
        return build_summary({}, "v", plan, tmp_path, target, {}, 0.0, BuildTiming())["eval"]

    write_checked_json(path, record)
    assert evaluation() == record
    path.write_text(json.dumps(record))  # an earlier version's, without a checksum
    assert evaluation() == record
    write_checked_json(path, record)
    _edit_value(path, {"well_lit": {"n": 4}})
    before = path.read_bytes()
    with pytest.raises(ValueError) as caught:
        evaluation()
    message = str(caught.value)
    assert "\n" not in message and message.startswith(f"{path} is damaged")
    assert message.endswith("run the build again (its eval writes it anew)")
    assert path.read_bytes() == before
