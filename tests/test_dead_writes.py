"""What the clean-up of dead writers (render.manifest.remove_dead_writes) may remove.

It removes only names this program writes: ``.staging-<pid>-<random>`` folders and
``.tmp-<file>.<pid>`` files whose ``pid`` is a process id this program could have had (a
positive 32-bit number in ASCII digits) and whose process is gone. A name with any other
number is a user's, is left alone and does not stop the command.
"""

from __future__ import annotations

from pathlib import Path

from _tiny_data import dead_pid

from render.manifest import pid_alive, remove_dead_temporaries
from render.outputs import RunWriter, remove_dead_staging

NOT_PIDS = ("0", "2147483648", "99999999999999999999999", "\u0663\u0664\u0665\u0666\u0667")
"""Numbers no writer of this program had: zero, beyond a 32-bit pid, non-ASCII digits."""


def test_pid_alive_is_false_for_numbers_no_process_has() -> None:
    assert pid_alive(0) is False and pid_alive(2**31) is False and pid_alive(10**30) is False


def test_staging_folders_named_with_a_number_no_writer_had_are_left(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    users = [out / f".staging-{n}-abcd1234" for n in NOT_PIDS]
    for folder in users:
        folder.mkdir()
        (folder / "notes.txt").write_text("the user's")
    dead = out / f".staging-{dead_pid()}-abcd1234"
    dead.mkdir()
    with RunWriter(out) as run:  # the clean-up ran without an error
        run.write_text("result.txt", "done")
    assert (out / "result.txt").read_text() == "done" and not dead.exists()
    assert all((f / "notes.txt").read_text() == "the user's" for f in users)
    assert remove_dead_staging(out) == []


def test_temporaries_named_with_a_number_no_writer_had_are_left(tmp_path: Path) -> None:
    users = [tmp_path / f".tmp-manifest.json.{n}" for n in NOT_PIDS]
    for path in users:
        path.write_text("the user's")
    dead = tmp_path / f".tmp-manifest.json.{dead_pid()}"
    dead.write_text("x")
    assert remove_dead_temporaries(tmp_path) == [dead]
    assert all(p.read_text() == "the user's" for p in users)


def test_a_temporary_with_a_non_ascii_shard_number_is_left(tmp_path: Path) -> None:
    pid = dead_pid()
    user = tmp_path / f".tmp-shard-\u0660\u0660\u0660\u0660\u0660.parquet.{pid}"
    user.write_text("the user's")
    dead = tmp_path / f".tmp-shard-00000.parquet.{pid}"
    dead.write_text("x")
    assert remove_dead_temporaries(tmp_path) == [dead] and user.read_text() == "the user's"


def test_a_name_with_a_trailing_newline_is_left(tmp_path: Path) -> None:
    # A regular expression's ``$`` also matches before a final newline: the whole name counts.
    pid = dead_pid()
    folder = tmp_path / f".staging-{pid}-abcd1234\n"
    folder.mkdir()
    (folder / "notes.txt").write_text("the user's")
    temporary = tmp_path / f".tmp-manifest.json.{pid}\n"
    temporary.write_text("the user's")
    assert remove_dead_staging(tmp_path) == [] and remove_dead_temporaries(tmp_path) == []
    assert (folder / "notes.txt").is_file() and temporary.is_file()
