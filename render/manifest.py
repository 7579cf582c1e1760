"""The dataset directory: ``manifest.json``, atomic shard writes and resume.

Layout of a dataset directory ``out``::

    manifest.json               header (task, settings, resolved config, its hash), versions,
                                renderer and camera info, and the shard list
    shard-00000.parquet         rows of shard 0
    shard-00000.images.npz      its images (when the task keeps images), ...

Crash safety: every file is written to a hidden temporary name in ``out``, flushed to disk,
then renamed (``os.replace`` is atomic), images before the table, and the manifest is rewritten
(atomically too) after each shard. A shard counts as done only when the manifest lists it and
its files are present with the recorded SHA-256 checksums. A job killed at any instant leaves
at worst a temporary file (removed on the next run) or a renamed shard not yet in the manifest
(recomputed: shards are deterministic). A second run of the same job therefore resumes and ends
with exactly the expected rows; a different job (header hash) in the same directory is refused.

Concurrency: a job holds an exclusive ``flock`` on the dataset directory itself (no lock file
is written) from before it reads the manifest until it ends; a second job into the same
directory, of this or another process, is refused at once with one line ("in use by another
job") and writes nothing. The lock dies with its process, so a killed job never leaves it
behind. Temporaries are named ``.tmp-<file>.<pid>`` after the process that writes them; a
resumed job removes only those of this program whose process is no longer alive.

Reading: every shard and image file read back is checked against the SHA-256 the manifest
records (:func:`verified_bytes`); a damaged file is one error line naming it, and re-running
the job that wrote the dataset re-makes exactly the damaged shards (resume recomputes every
shard whose files do not match their checksums).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import platform
import re
import shutil
import time
from collections.abc import Iterator, Mapping
from importlib import metadata
from pathlib import Path
from typing import Any

MANIFEST = "manifest.json"
FORMAT = "eatraj-dataset/1"
TMP_PREFIX = ".tmp-"
_TEMPORARY = re.compile(
    r"^\.tmp-(manifest\.json|shard-\d{5,}\.parquet|shard-\d{5,}\.images\.npz)\.(?P<pid>\d+)$",
    re.ASCII,
)
"""Names of this program's temporaries: ``.tmp-<file>.<pid of the writer>``."""


def shard_name(k: int) -> str:
    """File name of shard ``k``'s rows."""
    return f"shard-{k:05d}.parquet"


def images_name(k: int) -> str:
    """File name of shard ``k``'s images."""
    return f"shard-{k:05d}.images.npz"


def job_hash(header: Mapping[str, Any]) -> str:
    """SHA-256 of the canonical JSON (sorted keys, no spaces) of a job header (what defines the
    data) or of any JSON-ready object (a checked record's body, :mod:`render.checked_records`)."""
    text = json.dumps(header, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def versions() -> dict[str, str]:
    """Versions of Python and the packages that shape the data (read without importing)."""
    found = {"python": platform.python_version()}
    for dist in (
        "eatraj",
        "pybullet",
        "numpy",
        "pandas",
        "pyarrow",
        "torch",
        "opencv-python-headless",
    ):
        try:
            found[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return found


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


PID_LIMIT = 1 << 31
"""Process ids are below this (``pid_t`` is a signed 32-bit integer) and above 0."""


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists on this machine (``kill(pid, 0)``)."""
    if not 0 < pid < PID_LIMIT:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def directory_lock(out: Path) -> Iterator[None]:
    """Hold an exclusive lock on the dataset directory ``out`` for the block.

    Creates ``out`` (and missing parents) when needed and, when the block raises, removes the
    directories it created that are still empty, so a refused job leaves nothing behind.

    Raises
    ------
    ValueError
        Another job holds the lock.
    OSError
        ``out`` exists and is not a directory, or cannot be created.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OSError(f"cannot write to output directory {out}: not a directory")
    created: list[Path] = []
    for folder in reversed([out, *out.parents]):
        if not folder.exists():
            try:
                folder.mkdir()
            except FileExistsError:
                continue
            except OSError as exc:
                _remove_empty(created)
                raise OSError(f"cannot write to output directory {out}: {exc.strerror}") from exc
            created.append(folder)
    fd = os.open(out, os.O_RDONLY | os.O_DIRECTORY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise ValueError(
                    f"output directory {out} is in use by another job; wait for it to end or "
                    "use another --out"
                ) from exc
            raise
        try:
            yield
        except BaseException:
            _remove_empty(created)
            raise
    finally:
        os.close(fd)


def _remove_empty(created: list[Path]) -> None:
    """Remove the directories of ``created`` (in creation order) that are empty, deepest first."""
    for folder in reversed(created):
        try:
            folder.rmdir()
        except OSError:
            return


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same directory and a rename."""
    tmp = path.with_name(f"{TMP_PREFIX}{path.name}.{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` to ``path`` as sorted-key JSON, atomically (:func:`atomic_write`)."""
    text = json.dumps(data, indent=1, sort_keys=True, default=str) + "\n"
    atomic_write(Path(path), text.encode())


def remove_dead_writes(
    out: Path, prefix: str, pattern: re.Pattern[str], folders: bool
) -> list[Path]:
    """Remove what writers whose process is gone left in ``out``: the entries named ``prefix...``
    that match ``pattern`` (its group ``pid``: the writer's process id, a number this program
    writes, :func:`_writer_pid`) and are real folders (``folders``, removed with their contents)
    or regular files; links and other names are left alone. Returns the removed paths."""
    removed = []
    for path in sorted(Path(out).glob(f"{prefix}*")):
        match = pattern.fullmatch(path.name)  # all of it: ``$`` also matches before a final newline
        pid = None if match is None else _writer_pid(match["pid"])
        kind_ok = path.is_dir() if folders else path.is_file()
        if pid is None or path.is_symlink() or not kind_ok or pid_alive(pid):
            continue
        if folders:
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
        removed.append(path)
    return removed


def _writer_pid(text: str) -> int | None:
    """The process id a name's ``text`` gives, ``None`` unless it is one this program writes
    (``os.getpid()`` in ASCII digits: a number in ``1 .. PID_LIMIT - 1``)."""
    if not (text.isascii() and text.isdigit()):
        return None
    pid = int(text)
    return pid if 0 < pid < PID_LIMIT else None


def remove_dead_temporaries(out: Path) -> list[Path]:
    """Remove this program's temporaries in ``out`` whose writing process is not alive.

    Only regular files named ``.tmp-<dataset file>.<pid>`` (see :func:`atomic_write`) count;
    symlinks, folders and other names are left alone. Returns the removed paths.
    """
    return remove_dead_writes(out, TMP_PREFIX, _TEMPORARY, folders=False)


def verified_bytes(out: Path, name: str, sha256: Any) -> bytes:
    """The bytes of the dataset file ``out/name``, checked against its recorded ``sha256``.

    Raises
    ------
    ValueError
        The file is missing, not a regular file, or its SHA-256 differs (one line naming it).
    """
    path = out / name
    if not path.is_file():
        raise ValueError(
            f"dataset {out}: {name} is missing; re-run the job that wrote the dataset to re-make it"
        )
    data = path.read_bytes()
    if not isinstance(sha256, str) or hashlib.sha256(data).hexdigest() != sha256:
        raise ValueError(
            f"dataset {out}: {name} is damaged (its SHA-256 does not match manifest.json); "
            "re-run the job that wrote the dataset to re-make it"
        )
    return data


class Dataset:
    """An open dataset directory: its manifest and the shard bookkeeping of one run."""

    def __init__(self, out: Path, manifest: dict[str, Any]) -> None:
        self.out = out
        self.manifest = manifest

    @staticmethod
    def read_manifest(out: Path) -> dict[str, Any]:
        """The manifest of ``out``; ``ValueError`` when there is none or it is unreadable."""
        path = out / MANIFEST
        try:
            manifest = json.loads(path.read_text())
        except FileNotFoundError as exc:
            raise ValueError(f"{out} holds no dataset ({MANIFEST} not found)") from exc
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path} is not a valid dataset manifest: {exc}") from exc
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            raise ValueError(f"{path} is not an {FORMAT} manifest")
        n_shards, shards = manifest.get("n_shards"), manifest.get("shards")
        if not (type(n_shards) is int and n_shards >= 1 and isinstance(shards, dict)):
            raise ValueError(f"{path} is damaged (n_shards or shards missing or malformed)")
        return manifest

    @classmethod
    def open_existing(cls, out: Path, header: dict[str, Any]) -> Dataset | None:
        """The dataset of the job ``header`` in ``out`` (resume), or ``None`` when ``out`` is
        missing or empty. Writes nothing but the removal of this program's temporaries of dead
        processes; call it under :func:`directory_lock`.

        Raises
        ------
        ValueError
            ``out`` holds a different job, or files but no manifest.
        OSError
            ``out`` is not a directory.
        """
        if out.exists() and not out.is_dir():
            raise OSError(f"cannot write to output directory {out}: not a directory")
        if not out.exists():
            return None
        remove_dead_temporaries(out)
        if (out / MANIFEST).exists():
            manifest = cls.read_manifest(out)
            digest = job_hash(header)
            if manifest.get("job_hash") != digest:
                raise ValueError(
                    f"output directory {out} holds a different job (manifest hash "
                    f"{str(manifest.get('job_hash'))[:12]}, this job {digest[:12]}); "
                    "use another --out"
                )
            return cls(out, manifest)
        if any(out.iterdir()):
            raise ValueError(f"output directory {out} is not empty and holds no dataset manifest")
        return None

    @classmethod
    def create(
        cls, out: Path, header: dict[str, Any], info: dict[str, Any], n_shards: int
    ) -> Dataset:
        """Write the first manifest of the job ``header`` into the (empty) directory ``out``."""
        manifest = {
            "format": FORMAT,
            "job_hash": job_hash(header),
            **header,
            **info,
            "versions": versions(),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "n_shards": n_shards,
            "complete": False,
            "shards": {},
        }
        dataset = cls(out, manifest)
        try:
            dataset._save()
        except OSError as exc:
            raise OSError(f"cannot write to output directory {out}: {exc.strerror}") from exc
        return dataset

    def _save(self) -> None:
        text = json.dumps(self.manifest, indent=2, allow_nan=False, default=str) + "\n"
        atomic_write(self.out / MANIFEST, text.encode())

    def _shard_ok(self, k: int) -> bool:
        entry = self.manifest["shards"].get(str(k))
        if not isinstance(entry, dict) or not isinstance(entry.get("sha256"), str):
            return False
        files = {shard_name(k): entry["sha256"]}
        if entry.get("images_sha256") is not None:
            files[images_name(k)] = entry["images_sha256"]
        return all(
            (self.out / n).is_file() and _sha256(self.out / n) == h for n, h in files.items()
        )

    def pending_shards(self) -> list[int]:
        """Shards still to compute; entries whose files are missing or altered are dropped."""
        pending = [k for k in range(self.manifest["n_shards"]) if not self._shard_ok(k)]
        for k in pending:
            self.manifest["shards"].pop(str(k), None)
        return pending

    def write_shard(self, files: Any) -> None:
        """Write one shard's files atomically (images, then rows), then record it."""
        entry = {"rows": files.n_rows, "sha256": hashlib.sha256(files.table).hexdigest()}
        if files.images is not None:
            atomic_write(self.out / images_name(files.index), files.images)
            entry["images_sha256"] = hashlib.sha256(files.images).hexdigest()
        atomic_write(self.out / shard_name(files.index), files.table)
        self.manifest["shards"][str(files.index)] = entry
        self.manifest["complete"] = False
        self._save()

    def finish(self) -> dict[str, Any]:
        """Mark the dataset complete (every shard present) and return the manifest."""
        shards = self.manifest["shards"]
        missing = [k for k in range(self.manifest["n_shards"]) if str(k) not in shards]
        if missing:
            raise RuntimeError(f"dataset {self.out}: shards {missing[:5]} were not written")
        self.manifest["shards"] = {str(k): shards[str(k)] for k in range(self.manifest["n_shards"])}
        self.manifest["n_rows"] = sum(s["rows"] for s in shards.values())
        self.manifest["complete"] = True
        self._save()
        return self.manifest
