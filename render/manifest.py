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
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import time
from importlib import metadata
from pathlib import Path
from typing import Any

MANIFEST = "manifest.json"
FORMAT = "eatraj-dataset/1"
TMP_PREFIX = ".tmp-"


def shard_name(k: int) -> str:
    """File name of shard ``k``'s rows."""
    return f"shard-{k:05d}.parquet"


def images_name(k: int) -> str:
    """File name of shard ``k``'s images."""
    return f"shard-{k:05d}.images.npz"


def job_hash(header: dict[str, Any]) -> str:
    """SHA-256 of the canonical JSON of a job header (what defines the data)."""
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
        return manifest

    @classmethod
    def open_or_create(
        cls, out: Path, header: dict[str, Any], info: dict[str, Any], n_shards: int
    ) -> Dataset:
        """Open ``out`` for the job ``header`` (resume) or create it.

        Raises
        ------
        ValueError
            ``out`` holds a different job, or files but no manifest.
        OSError
            ``out`` cannot be created or written.
        """
        digest = job_hash(header)
        if (out / MANIFEST).exists():
            manifest = cls.read_manifest(out)
            if manifest.get("job_hash") != digest:
                raise ValueError(
                    f"output directory {out} holds a different job (manifest hash "
                    f"{str(manifest.get('job_hash'))[:12]}, this job {digest[:12]}); "
                    "use another --out"
                )
            dataset = cls(out, manifest)
            dataset._remove_temporaries()
            return dataset
        if out.exists() and not out.is_dir():
            raise OSError(f"cannot write to output directory {out}: not a directory")
        if out.is_dir() and any(out.iterdir()):
            raise ValueError(f"output directory {out} is not empty and holds no dataset manifest")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OSError(f"cannot write to output directory {out}: {exc.strerror}") from exc
        manifest = {
            "format": FORMAT,
            "job_hash": digest,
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

    def _remove_temporaries(self) -> None:
        for path in self.out.glob(f"{TMP_PREFIX}*"):
            path.unlink(missing_ok=True)

    def _save(self) -> None:
        text = json.dumps(self.manifest, indent=2, allow_nan=False, default=str) + "\n"
        atomic_write(self.out / MANIFEST, text.encode())

    def _shard_ok(self, k: int) -> bool:
        entry = self.manifest["shards"].get(str(k))
        if entry is None:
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
