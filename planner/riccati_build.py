"""Build the ``RICCATI`` kernel ahead of time (numba ``pycc``), for :mod:`planner.riccati`.

``python -m planner.riccati_build`` compiles :func:`planner.riccati_ipm.solve` for this CPU into
``planner/<build_name>.<ext>`` next to the kernel's source (about 40 s) and removes the builds
of older sources that this command wrote there: those it recorded in ``_riccati_aot_builds.json``
(name and SHA-256) that still hold the recorded bytes, regular files only, never links.
``setup.sh`` runs it; where it fails (no C compiler) plans use the JIT kernel instead.
"""

from __future__ import annotations

import json
import os
import re
import sys
import sysconfig
from pathlib import Path

from envelope.envelope_file import file_sha256
from planner.riccati import SOURCE, build_name

SIGNATURE = (
    "Tuple((f8[:,::1], f8[:,::1], f8[:,::1], f8, f8, i8, i8))("
    "f8[:,::1], f8[:,::1], f8[::1], f8[:,::1], f8[::1], f8[:,::1], f8[:,::1], f8[:,::1], f8,"
    " f8[:,:,::1], f8[:,::1], b1, f8, i8[::1], f8[::1], f8[::1], f8[:,:,::1], f8[:,::1], f8, i8)"
)
"""The exported ``solve``: :func:`planner.riccati_ipm.solve` with the cones as five arrays."""

BUILD = re.compile(r"_riccati_aot_[0-9a-f]{16}\..+")
"""File names of builds (:func:`planner.riccati.build_name` plus the extension suffix)."""

RECORD = "_riccati_aot_builds.json"
"""The builds this command wrote in a directory: ``{file name: sha256}``."""


def build(directory: Path = SOURCE.parent) -> Path:
    """Compile the present kernel into ``directory`` and return the built file; earlier builds
    there (other digests, regular files only) are removed."""
    from numba.pycc import CC

    from planner import riccati_ipm

    name = build_name()
    cc = CC(name)
    cc.output_dir = str(directory)
    cc.target_cpu = "host"
    cc.verbose = False

    @cc.export("solve", SIGNATURE)
    def solve(A, B, x0, Q, q, R, lo, hi, penalty, G, g, has_mu, c_mu, node, e, top, M, m0, tol,
              max_iter):  # fmt: skip
        cones = (node, e, top, M, m0)
        return riccati_ipm.solve(
            A, B, x0, Q, q, R, lo, hi, penalty, G, g, has_mu, c_mu, cones, tol, max_iter
        )

    cc.compile()
    built = directory / (name + sysconfig.get_config_var("EXT_SUFFIX"))
    remove_old_builds(directory, built)
    tmp = directory / f".{RECORD}.{os.getpid()}"
    tmp.write_text(json.dumps({built.name: file_sha256(built)}))
    os.replace(tmp, directory / RECORD)
    return built


def remove_old_builds(directory: Path, keep: Path) -> list[Path]:
    """Remove the builds that :data:`RECORD` in ``directory`` lists, other than ``keep``: only
    a regular file (not a link) directly in ``directory`` whose recorded name is a build's
    whole name (no path separators) and that still holds the recorded SHA-256 (a file put in
    its place is kept); returns what was removed."""
    record_path = directory / RECORD
    try:
        if record_path.is_symlink():
            return []
        recorded = json.loads(record_path.read_text())
    except (OSError, ValueError):
        return []
    removed = []
    for name, digest in sorted(recorded.items() if isinstance(recorded, dict) else ()):
        old = directory / str(name)
        if (
            old.name == str(name)
            and BUILD.fullmatch(old.name)
            and old != keep
            and old.is_file()
            and not old.is_symlink()
            and file_sha256(old) == digest
        ):
            old.unlink()
            removed.append(old)
    return removed


def main() -> int:
    """Build; one line on stdout (the file) or on stderr (why not), exit status 0 or 1."""
    try:
        print(f"RICCATI ahead-of-time build: {build()}")
    except Exception as exc:  # noqa: BLE001 - any failure means: use the JIT kernel
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(
            f"riccati_build: no ahead-of-time build ({message}); plans use the JIT", file=sys.stderr
        )
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
