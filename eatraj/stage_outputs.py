"""The files a stage wrote: recorded with their SHA-256, verified on skip, the stale ones removed.

A stage's outputs are the regular files under its directory that the stage's run created or
replaced (a snapshot of ``(inode, size, mtime)`` before and after the run tells them apart from
files that were there before, such as the user's) plus every file under the job directories the
stage used (a resumed job rewrites nothing, but its shards are the stage's). They are recorded
in ``stage.json`` as ``{relative path: sha256}``. Only recorded files are ever removed: after a
successful rerun, the recorded files of the previous run that this run did not write (e.g. the
dataset of a changed grid). Nothing here follows a symbolic link: links are neither recorded,
read nor removed, and directories are walked without entering links.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable, Mapping
from pathlib import Path

IGNORED_PREFIXES = (".staging-", ".tmp-", ".stage.json.")
"""Names of this program's temporaries (never outputs)."""


def _regular_files(root: Path) -> Iterable[Path]:
    """Regular files under ``root`` (not links), walked without following links."""
    if root.is_symlink() or not root.is_dir():
        return
    for folder, dirs, files in os.walk(root, followlinks=False):
        dirs[:] = [d for d in dirs if not d.startswith(IGNORED_PREFIXES)]
        for name in files:
            path = Path(folder) / name
            if not name.startswith(IGNORED_PREFIXES) and not path.is_symlink() and path.is_file():
                yield path


def snapshot(stage_dir: Path, exclude: str) -> dict[str, tuple[int, int, int]]:
    """``{relative path: (inode, size, mtime_ns)}`` of the regular files under ``stage_dir``,
    without the top-level file named ``exclude`` (the marker)."""
    out = {}
    for path in _regular_files(stage_dir):
        rel = path.relative_to(stage_dir).as_posix()
        if rel != exclude:
            st = path.stat()
            out[rel] = (st.st_ino, st.st_size, st.st_mtime_ns)
    return out


def sha256(path: Path) -> str:
    """SHA-256 hex digest of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def written(
    stage_dir: Path,
    before: dict[str, tuple[int, int, int]],
    after: dict[str, tuple[int, int, int]],
    job_dirs: Iterable[Path] = (),
) -> dict[str, str]:
    """``{relative path: sha256}`` of the files the run created or replaced, and of every
    file under ``job_dirs`` (directories inside ``stage_dir``)."""
    names = {rel for rel, stat in after.items() if before.get(rel) != stat}
    for job in job_dirs:
        names |= {p.relative_to(stage_dir).as_posix() for p in _regular_files(Path(job))}
    return {rel: sha256(stage_dir / rel) for rel in sorted(names)}


def _inside_without_links(stage_dir: Path, rel: str) -> Path | None:
    """``stage_dir / rel`` if no component below ``stage_dir`` is a link and it stays inside."""
    path = stage_dir
    for part in Path(rel).parts:
        if part in ("", ".", "..") or path.is_symlink():
            return None
        path = path / part
    return None if path.is_symlink() else path


def first_damaged(stage_dir: Path, outputs: dict[str, str]) -> str | None:
    """The first recorded output that is missing, not a regular file or changed, else ``None``."""
    for rel, digest in sorted(outputs.items()):
        path = _inside_without_links(stage_dir, rel)
        if path is None or not path.is_file() or sha256(path) != digest:
            return rel
    return None


def remove_stale(stage_dir: Path, stale: Mapping[str, str]) -> None:
    """Remove the recorded files ``stale`` (relative path -> the SHA-256 recorded when the stage
    wrote it) that still hold those bytes, and the folders they leave empty; a file changed
    since (a user's), links, non-files and anything outside ``stage_dir`` are left alone."""
    folders = set()
    for rel, digest in stale.items():
        path = _inside_without_links(stage_dir, rel)
        if path is not None and path.is_file() and sha256(path) == digest:
            path.unlink()
            folders |= {p for p in path.parents if stage_dir in p.parents}
    for folder in sorted(folders, key=lambda p: len(p.parts), reverse=True):
        try:
            folder.rmdir()  # only when empty: a user's file keeps its folder
        except OSError:
            pass
