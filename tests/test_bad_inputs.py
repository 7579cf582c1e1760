"""The bad-input table (docs/bad-inputs.md): every case exits 1 with one line and changes nothing.

Each case runs ``eatraj.cli.main(argv)`` in-process in its own folder (its config files and
inputs are written there first; ``--out`` is always inside it). A case passes when the exit code
is 1, stderr is exactly one line starting with ``eatraj``, with no traceback and no "internal
error", and every file under the case's folder and the shared datasets is unchanged afterwards
(so nothing was left in ``--out`` and no file of the user's was changed or removed).

The table is generated from the results: ``EATRAJ_WRITE_BAD_INPUTS=1 .venv/bin/python -m pytest
tests/test_bad_inputs.py`` rewrites docs/bad-inputs.md; the default run compares it with the
committed file, so a changed message or a new case fails until the table is regenerated.
Paths in messages are shown as ``<case>``, ``<render>``, ``<measure>`` and ``<repo>``, hex digests
as ``<hash>``, the lists of known config keys as ``...`` (they grow with every new option).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shlex
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
import pytest
import torch
from _tiny_data import TINY_RENDER, TINY_STATES, rewrite_manifest_sha, run_cli, snapshot, tiny_job
from safetensors.torch import save_file

from eatraj.cli import main
from perception.network import KeypointNet
from render.checked_records import checked_json
from render.engines import DaskEngine
from render.manifest import directory_lock
from render.target import load_target

REPO = Path(__file__).resolve().parents[1]
TABLE = REPO / "docs" / "bad-inputs.md"
WRITE_ENV = "EATRAJ_WRITE_BAD_INPUTS"
COMMANDS = (
    "render",
    "measure",
    "perception train",
    "perception eval",
    "perception record-selection",
    "envelope fit",
    "envelope show",
    "plan dubins",
    "plan rendezvous",
    "pipeline",
    "perception build",
)

TINY_MEASURE = tiny_job(
    3, 6, 9, [*TINY_STATES, [0.0, -15.0, 5.0, 0.0, 0.0, 0.0], [10.0, 10.0, 0.0, 0.0, 0.0, 0.0]]
)


@dataclass
class Ctx:
    """Where a case runs: its folder ``d`` and the shared, read-only inputs."""

    d: Path
    render: Path
    measure: Path
    noimages: Path


@dataclass
class Case:
    """One bad input: the argv template (``{d}``, ``{render}``, ``{measure}``, ``{noimages}``,
    ``{repo}`` are substituted), files to write into the case folder and an optional setup."""

    command: str
    name: str
    argv: str
    files: dict[str, str | bytes] = field(default_factory=dict)
    setup: Callable[[Ctx], None] | None = None
    hold_lock: str | None = None
    excluded: str | None = None


# ----------------------------------------------------------------------------- helpers of setups
def _weights(
    path: Path,
    keypoints: int = 11,
    size: str = "[128, 128]",
    nan: bool = False,
    meta: dict[str, str] | None = None,
) -> None:
    net = KeypointNet(keypoints)
    if nan:
        with torch.no_grad():
            next(net.parameters()).fill_(float("nan"))
    names = (
        list(load_target().keypoint_names)
        if keypoints == 11
        else [f"k{i}" for i in range(keypoints)]
    )
    tensors = {k: v.contiguous() for k, v in net.state_dict().items()}
    metadata = {
        "format": "eatraj-keypoint-weights",
        "architecture": "keypoint-cnn-v1",
        "keypoints": json.dumps(names),
        "image_size": size,
        "provenance": json.dumps({"dataset_root_seeds": [3]}),
        **(meta or {}),
    }
    save_file(tensors, str(path), metadata=metadata)


def weights(**kwargs) -> Callable[[Ctx], None]:
    """Setup: a crafted weights file ``{d}/m.safetensors``."""
    return lambda c: _weights(c.d / "m.safetensors", **kwargs)


def copy_render(change: Callable[[Path], None] | None = None) -> Callable[[Ctx], None]:
    """Setup: a copy of the shared render dataset in ``{d}/ds``, then ``change(ds)``."""

    def setup(c: Ctx) -> None:
        shutil.copytree(c.render, c.d / "ds")
        if change is not None:
            change(c.d / "ds")

    return setup


def copy_measure(change: Callable[[Path], None]) -> Callable[[Ctx], None]:
    def setup(c: Ctx) -> None:
        shutil.copytree(c.measure, c.d / "ds")
        change(c.d / "ds")

    return setup


def flip(name: str) -> Callable[[Path], None]:
    def change(ds: Path) -> None:
        data = bytearray((ds / name).read_bytes())
        data[len(data) // 2] ^= 0x55
        (ds / name).write_bytes(bytes(data))

    return change


def unreadable_images(ds: Path) -> None:
    garbage = b"PK\x03\x04 truncated" * 8
    (ds / "shard-00000.images.npz").write_bytes(garbage)
    rewrite_manifest_sha(ds, 0, "images_sha256", garbage)


def image_reference(ref: str) -> Callable[[Path], None]:
    def change(ds: Path) -> None:
        shard = ds / "shard-00000.parquet"
        frame = pd.read_parquet(shard)
        frame["image_file"] = ref
        frame.to_parquet(shard, index=False)
        rewrite_manifest_sha(ds, 0, "sha256", shard.read_bytes())

    return change


def image_index(ds: Path) -> None:
    shard = ds / "shard-00000.parquet"
    frame = pd.read_parquet(shard)
    frame["image_index"] = 99
    frame.to_parquet(shard, index=False)
    rewrite_manifest_sha(ds, 0, "sha256", shard.read_bytes())


def drop_attitude(ds: Path) -> None:
    """Remove the target attitude columns from every shard (checksums recorded)."""
    manifest = json.loads((ds / "manifest.json").read_text())
    for k in range(manifest["n_shards"]):
        shard = ds / f"shard-{k:05d}.parquet"
        pd.read_parquet(shard).drop(columns=["target_qw"]).to_parquet(shard, index=False)
        rewrite_manifest_sha(ds, k, "sha256", shard.read_bytes())


def manifest_edit(edit: Callable[[dict], None]) -> Callable[[Path], None]:
    def change(ds: Path) -> None:
        manifest = json.loads((ds / "manifest.json").read_text())
        edit(manifest)
        (ds / "manifest.json").write_text(json.dumps(manifest))

    return change


def remove(name: str) -> Callable[[Path], None]:
    return lambda ds: (ds / name).unlink()


def mkdirs(*names: str, files: dict[str, str] | None = None) -> Callable[[Ctx], None]:
    def setup(c: Ctx) -> None:
        for name in names:
            (c.d / name).mkdir(parents=True)
        for name, text in (files or {}).items():
            (c.d / name).write_text(text)

    return setup


def symlinked_report(c: Ctx) -> None:
    """Setup: ``{d}/out/report`` is a symlink to ``{d}/mine`` (which holds a file)."""
    (c.d / "mine").mkdir()
    (c.d / "mine" / "keep.txt").write_text("mine")
    (c.d / "out").mkdir()
    (c.d / "out" / "report").symlink_to(c.d / "mine")


def checkpoint(data: bytes | None = None, config_hash: str = "other") -> Callable[[Ctx], None]:
    """Setup: ``{d}/run/checkpoint.safetensors``, raw ``data`` or a valid file of another run."""

    def setup(c: Ctx) -> None:
        (c.d / "run").mkdir()
        path = c.d / "run" / "checkpoint.safetensors"
        if data is not None:
            path.write_bytes(data)
        else:
            meta = {"config_hash": config_hash, "epoch": "1", "history": "[]", "steps": "{}"}
            save_file({"x": torch.zeros(1)}, str(path), metadata=meta)

    return setup


def envelope(change: dict | None = None, raw: str | bytes | None = None) -> dict[str, str | bytes]:
    """Files: ``{d}/env.json``, the default envelope with ``change`` (or ``raw`` text)."""
    if raw is not None:
        return {"env.json": raw}
    data = json.loads((REPO / "data" / "envelope_default.json").read_text())
    data.update(change or {})
    return {"env.json": json.dumps(data)}


def cfg(text: str | bytes) -> dict[str, str | bytes]:
    return {"c.toml": text}


def family(
    command: str,
    argv: str,
    cases: list[tuple[str, str | bytes | dict[str, str | bytes] | Callable[[Ctx], None]]],
) -> list[Case]:
    """Cases of ``command`` that run the same ``argv`` and differ in one input, in table order:
    ``(name, config)`` (the text of ``{d}/c.toml``), ``(name, files)`` or ``(name, setup)``."""
    return [
        Case(command, name, argv, setup=v)
        if callable(v)
        else Case(command, name, argv, v if isinstance(v, dict) else cfg(v))
        for name, v in cases
    ]


# --------------------------------------------------------------------------------------- cases
R = "render --config {d}/c.toml --out {d}/out"
M = "measure --config {d}/c.toml --out {d}/out"
MS = "measure --config {repo}/data/configs/measure_smoke.toml --out {d}/out"
T = "perception train --data {render} --out {d}/out"
E = "perception eval --out {d}/out"
F = "envelope fit --data {measure} --out {d}/out"
D = "plan dubins --out {d}/out"
Z = "plan rendezvous --out {d}/out"
P = "pipeline --out {d}/out"
SMOKE = (REPO / "data" / "configs" / "render_smoke.toml").read_text()
TLS_PEM = {"ca.pem": "x", "cert.pem": "x", "key.pem": "x"}
TLS = "--tls-ca-file {d}/ca.pem --tls-cert {d}/cert.pem --tls-key {d}/key.pem"
BINARY = bytes(range(128, 256))
SMALL_BATCH = "batch_size = 2\nholdout_fraction = 0.34\n"

CASES: list[Case] = [
    # ------------------------------------------------------------------------------- render
    Case("render", "no --out", "render"),
    Case("render", "unknown option", "render --out {d}/out --colour red"),
    Case("render", "--workers not an integer", "render --out {d}/out --workers two"),
    Case("render", "--engine not a choice", "render --out {d}/out --engine gpu"),
    Case("render", "--workers negative", "render --out {d}/out --workers -1"),
    Case("render", "config file missing", "render --config {d}/none.toml --out {d}/out"),
    Case("render", "config is a directory", "render --config {d} --out {d}/out"),
    *family(
        "render",
        R,
        [
            ("config is binary", BINARY),
            ("config is not TOML", "samples_per_state = = 3\n"),
            ("unknown top-level key", "colour = 1\n"),
            ("unknown grid key", "[grid]\nradius = 3\n"),
            ("unknown scene table", "[scene.moon]\nx = 1\n"),
            ("samples_per_state a string", 'samples_per_state = "4"\n'),
            ("samples_per_state 0", "samples_per_state = 0\n"),
            ("samples_per_state a float", "samples_per_state = 2.5\n"),
            ("shard_size 0", "shard_size = 0\n"),
            ("root_seed negative", "root_seed = -1\n"),
            ("image_compression 10", "image_compression = 10\n"),
            ("workers -1 in the config", "workers = -1\n"),
            ("keep_images a string", 'keep_images = "yes"\n'),
            ("engine not a choice", 'engine = "gpu"\n'),
            ("grid kind unknown", '[grid]\nkind = "polar"\n'),
            ("grid axis empty", "[grid]\nrange_m = []\n"),
            ("grid axis NaN", "[grid]\nrange_m = [10.0, nan]\n"),
            ("grid axis inf", "[grid]\nazimuth_deg = [inf]\n"),
            ("grid axis not a list", "[grid]\nrange_m = 10.0\n"),
            ("listed state of 3 values", '[grid]\nkind = "list"\nstates = [[1, 2, 3]]\n'),
            ("state list empty", '[grid]\nkind = "list"\nstates = []\n'),
            ("state inside the target", '[grid]\nkind = "list"\nstates = [[0.1, 0, 0, 0, 0, 0]]\n'),
            ("cartesian grid without axes", '[grid]\nkind = "cartesian"\n'),
            ("camera width 0", "[scene.camera]\nwidth = 0\n"),
            ("camera height -5", "[scene.camera]\nheight = -5\n"),
            ("camera width 1.5", "[scene.camera]\nwidth = 1.5\n"),
            ("camera fov 0", "[scene.camera]\nfov_deg = 0.0\n"),
            ("camera fov 180", "[scene.camera]\nfov_deg = 180.0\n"),
            ("camera fov -30", "[scene.camera]\nfov_deg = -30.0\n"),
            ("camera near 0", "[scene.camera]\nnear = 0.0\n"),
            ("camera far below near", "[scene.camera]\nnear = 5.0\nfar = 1.0\n"),
            ("camera 20000 x 20000", "[scene.camera]\nwidth = 20000\nheight = 20000\n"),
            (
                "camera 16000 x 16000 (pixel limit)",
                "[scene.camera]\nwidth = 16000\nheight = 16000\n",
            ),
            ("supersample 5", "[scene]\nsupersample = 5\n"),
            (
                "supersample 4 at 4096 px (pixel limit)",
                "[scene]\nsupersample = 4\n[scene.camera]\nwidth = 4096\nheight = 4096\n",
            ),
            ("keypoint margin negative", "[scene]\nkeypoint_margin_m = -1.0\n"),
            ("Sun direction zero", "[scene.sun]\ndirection = [0.0, 0.0, 0.0]\n"),
            ("Sun direction of 2 values", "[scene.sun]\ndirection = [1.0, 0.0]\n"),
            ("Sun ambient above 1", "[scene.sun]\nambient = 2.0\n"),
            ("Earth probability 1.5", "[scene.earth]\nprobability = 1.5\n"),
            ("Earth radius 95 deg", "[scene.earth]\nradius_deg = [20.0, 95.0]\n"),
            ("noise full well 0", "[scene.noise]\nfull_well = 0.0\n"),
            ("noise exposure decreasing", "[scene.noise]\nexposure = [1.2, 0.8]\n"),
            (
                "a 10^9-state grid",
                (
                    "[grid]\nrange_m = [" + ", ".join(f"{10 + i}.0" for i in range(1000)) + "]\n"
                    "azimuth_deg = [" + ", ".join(f"{i * 0.3:.1f}" for i in range(1000)) + "]\n"
                    "elevation_deg = ["
                    + ", ".join(f"{-80 + i * 0.16:.2f}" for i in range(1000))
                    + "]\n"
                ),
            ),
            ("10^9 samples per state", "samples_per_state = 1000000000\n"),
            (
                "62.5 M shards",
                (
                    "samples_per_state = 62500\nshard_size = 1\n[grid]\n"
                    "range_m = [10.0, 20.0]\nazimuth_deg = [0.0, 90.0, 180.0, 270.0]\n"
                    "elevation_deg = [0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 85.0]\n"
                    "vx = [0.0, 0.1]\nvy = [0.0, 0.1]\nvz = [0.0, 0.1]\n"
                ),
            ),
            ("shard of 4.9 GB of images", "shard_size = 100000\nsamples_per_state = 1000\n"),
        ],
    ),
    Case(
        "render",
        "--scheduler with the local engine",
        R + " --scheduler tcp://127.0.0.1:9",
        cfg(SMOKE),
    ),
    Case(
        "render",
        "scheduler address malformed",
        R + " --engine dask --scheduler nonsense",
        cfg(SMOKE),
    ),
    Case(
        "render",
        "scheduler address with a bad port",
        R + " --engine dask --scheduler tcp://h:0",
        cfg(SMOKE),
    ),
    Case(
        "render",
        "unreachable scheduler",
        R + " --engine dask --scheduler tcp://127.0.0.1:1",
        cfg(SMOKE),
    ),
    Case(
        "render",
        "TLS options incomplete",
        R + " --engine dask --scheduler tls://127.0.0.1:1 --tls-ca-file {d}/ca.pem",
        {**cfg(SMOKE), **TLS_PEM},
    ),
    Case(
        "render",
        "TLS certificate missing",
        R + " --engine dask --scheduler tls://127.0.0.1:1 "
        "--tls-ca-file {d}/ca.pem --tls-cert {d}/none.pem --tls-key {d}/key.pem",
        {**cfg(SMOKE), **TLS_PEM},
    ),
    Case(
        "render",
        "TLS with a tcp:// scheduler",
        R + " --engine dask --scheduler tcp://127.0.0.1:1 " + TLS,
        {**cfg(SMOKE), **TLS_PEM},
    ),
    Case(
        "render",
        "tls:// scheduler without certificates",
        R + " --engine dask --scheduler tls://127.0.0.1:1",
        cfg(SMOKE),
    ),
    Case(
        "render",
        "TLS with the local Dask cluster",
        R + " --engine dask " + TLS,
        {**cfg(SMOKE), **TLS_PEM},
    ),
    Case("render", "--out is a file", "render --config {d}/c.toml --out {d}/c.toml", cfg(SMOKE)),
    Case(
        "render",
        "--out holds other files",
        R,
        cfg(SMOKE),
        mkdirs("out", files={"out/notes.txt": "mine"}),
    ),
    Case(
        "render",
        "--out holds another job",
        "render --config {d}/c.toml --out {d}/ds",
        cfg(SMOKE),
        copy_render(),
    ),
    Case(
        "render",
        "--out manifest not JSON",
        "render --config {d}/c.toml --out {d}/ds",
        cfg(SMOKE),
        copy_render(lambda ds: (ds / "manifest.json").write_text("{")),
    ),
    Case(
        "render",
        "--out in use by another job",
        "render --config {d}/ds.toml --out {d}/ds",
        {"ds.toml": TINY_RENDER},
        copy_render(),
        hold_lock="ds",
    ),
    # ------------------------------------------------------------------------------ measure
    Case("measure", "no --out", "measure"),
    Case("measure", "--model missing", MS + " --model {d}/none.safetensors"),
    Case("measure", "--model a directory", MS + " --model {d}"),
    *family(
        "measure",
        MS + " --model {d}/m.safetensors",
        [
            ("--model not a weights file", {"m.safetensors": "not weights"}),
            ("--model of another format", weights(meta={"format": "something-else"})),
            ("--model for 3 keypoints", weights(keypoints=3)),
            ("--model for 64 x 64 images", weights(size="[64, 64]")),
            ("--model image_size [128]", weights(size="[128]")),
            ("--model image_size a string", weights(size='"[128, 128]"')),
            ("--model image_size 10^6", weights(size="[1000000, 1000000]")),
            ("--model provenance a list", weights(meta={"provenance": "[1, 2]"})),
            ("--model architecture unknown", weights(meta={"architecture": "resnet-99"})),
            ("--model NaN weights", weights(nan=True)),
            (
                "--model 10^6 keypoints",
                weights(
                    keypoints=3, meta={"keypoints": json.dumps([f"k{i}" for i in range(10**6)])}
                ),
            ),
        ],
    ),
    *family(
        "measure",
        M,
        [
            ("model from the config missing", 'model = "none.safetensors"\n'),
            ("pnp method unknown", '[pnp]\nmethod = "dlt"\n'),
            ("pnp min_points 3", "[pnp]\nmin_points = 3\n"),
            ("pnp range_min above range_max", "[pnp]\nrange_min_m = 50.0\nrange_max_m = 10.0\n"),
            ("pnp conf_min 2", "[pnp]\nconf_min = 2.0\n"),
            ("detector window -1", "[detector]\nwindow = -1\n"),
            ("detector zoom_fill 1.5", "[detector]\nzoom_fill = [1.5]\n"),
            ("detector combine unknown", '[detector]\ncombine = "mean"\n'),
            ("range_edges_m one value", "range_edges_m = [5.0]\n"),
            ("range_edges_m decreasing", "range_edges_m = [20.0, 10.0]\n"),
            ("samples_per_state 0", "samples_per_state = 0\n"),
            ("unknown key", "threshold = 3\n"),
            ("camera fov 0", "[scene.camera]\nfov_deg = 0.0\n"),
            ("camera 64 x 64 for the 128 x 128 model", "[scene.camera]\nwidth = 64\nheight = 64\n"),
            ("10^9 samples per state", "samples_per_state = 1000000000\n"),
        ],
    ),
    Case("measure", "--scheduler with the local engine", MS + " --scheduler tcp://127.0.0.1:9"),
    Case("measure", "unreachable scheduler", MS + " --engine dask --scheduler tcp://127.0.0.1:1"),
    Case("measure", "config is binary", M, cfg(BINARY)),
    Case(
        "measure",
        "--out holds a render dataset",
        MS.replace("{d}/out", "{d}/ds"),
        {},
        copy_render(),
    ),
    # --------------------------------------------------------------------- perception train
    Case("perception train", "no --out", "perception train --data {render}"),
    Case("perception train", "no --data", "perception train --out {d}/out"),
    Case("perception train", "--data missing", "perception train --data {d}/none --out {d}/out"),
    Case(
        "perception train",
        "--data a file",
        "perception train --data {d}/c.toml --out {d}/out",
        cfg(""),
    ),
    Case(
        "perception train",
        "--data without a manifest",
        "perception train --data {d}/ds --out {d}/out",
        {},
        mkdirs("ds"),
    ),
    Case(
        "perception train",
        "--data a measurement set without images",
        "perception train --data {measure} --out {d}/out",
    ),
    Case(
        "perception train",
        "--data a render set without images",
        "perception train --data {noimages} --out {d}/out",
    ),
    *family(
        "perception train",
        "perception train --data {d}/ds --out {d}/out",
        [
            ("shard damaged (one byte)", copy_render(flip("shard-00001.parquet"))),
            ("shard missing", copy_render(remove("shard-00002.parquet"))),
            ("image file damaged (one byte)", copy_render(flip("shard-00000.images.npz"))),
            ("image file not a zip (checksum recorded)", copy_render(unreadable_images)),
            ("image file missing", copy_render(remove("shard-00001.images.npz"))),
            ("image reference ../x.npz", copy_render(image_reference("../x.npz"))),
            ("image reference /etc/passwd", copy_render(image_reference("/etc/passwd"))),
            ("image index out of range", copy_render(image_index)),
            (
                "dataset not complete",
                copy_render(manifest_edit(lambda m: m.update(complete=False))),
            ),
            ("manifest without shards", copy_render(manifest_edit(lambda m: m.pop("shards")))),
            (
                "manifest of another format",
                copy_render(manifest_edit(lambda m: m.update(format="other/9"))),
            ),
            (
                "manifest without the camera matrix",
                copy_render(manifest_edit(lambda m: m.pop("camera"))),
            ),
            (
                "manifest keypoint_names a number",
                copy_render(manifest_edit(lambda m: m.update(keypoint_names=11))),
            ),
            ("rows without the target attitude", copy_render(drop_attitude)),
            (
                "manifest lists no shard 1",
                copy_render(manifest_edit(lambda m: m["shards"].pop("1"))),
            ),
        ],
    ),
    Case("perception train", "--epochs 0", T + " --epochs 0"),
    Case("perception train", "--epochs not an integer", T + " --epochs many"),
    Case("perception train", "--seed not an integer", T + " --seed 1.5"),
    Case("perception train", "batch_size 1", T + " --config {d}/c.toml", cfg("batch_size = 1\n")),
    Case("perception train", "fewer samples than batch_size", T),
    *family(
        "perception train",
        T + " --config {d}/c.toml",
        [
            ("lr 0", "lr = 0.0\n"),
            ("holdout_fraction 1.5", "holdout_fraction = 1.5\n"),
            ("threads 0", "threads = 0\n"),
            ("augment scale decreasing", "[augment]\nscale = [1.2, 0.9]\n"),
            ("unknown key", "momentum = 0.9\n"),
        ],
    ),
    Case(
        "perception train",
        "--init missing",
        T + " --config {d}/c.toml --init {d}/none.st",
        cfg(SMALL_BATCH),
    ),
    Case("perception train", "--init a directory", T + " --init {d}"),
    Case(
        "perception train",
        "--init not a weights file",
        T + " --config {d}/c.toml --init {d}/m.safetensors",
        {"m.safetensors": b"\x00" * 64, **cfg(SMALL_BATCH)},
    ),
    Case(
        "perception train",
        "--init NaN weights",
        T + " --config {d}/c.toml --init {d}/m.safetensors",
        cfg(SMALL_BATCH),
        weights(nan=True),
    ),
    Case(
        "perception train",
        "--init for other keypoints",
        T + " --config {d}/c.toml --init {d}/m.safetensors",
        cfg("batch_size = 2\nholdout_fraction = 0.34\n"),
        weights(keypoints=3),
    ),
    Case(
        "perception train",
        "checkpoint truncated in --out",
        "perception train --config {d}/c.toml --data {render} --out {d}/run",
        cfg("batch_size = 2\nholdout_fraction = 0.34\nepochs = 1\n"),
        checkpoint(b'\x10\x00\x00\x00\x00\x00\x00\x00{"x":'),
    ),
    Case(
        "perception train",
        "checkpoint of another run in --out",
        "perception train --config {d}/c.toml --data {render} --out {d}/run",
        cfg("batch_size = 2\nholdout_fraction = 0.34\nepochs = 1\n"),
        checkpoint(),
    ),
    Case(
        "perception train",
        "--out is a file",
        "perception train --data {render} --out {d}/c.toml",
        cfg(""),
    ),
    # ---------------------------------------------------------------------- perception eval
    Case("perception eval", "no --out", "perception eval"),
    Case("perception eval", "--model missing", E + " --model {d}/none.safetensors"),
    Case("perception eval", "--model a directory", E + " --model {d}"),
    *family(
        "perception eval",
        E + " --model {d}/m.safetensors",
        [
            ("--model not a weights file", {"m.safetensors": "{}"}),
            ("--model for 3 keypoints", weights(keypoints=3)),
            ("--model NaN weights", weights(nan=True)),
            ("--model provenance a list", weights(meta={"provenance": '["a"]'})),
            ("--model keypoints not names", weights(keypoints=3, meta={"keypoints": "[1, 2, 3]"})),
        ],
    ),
    Case("perception eval", "--seed of the model's training data", E + " --seed 105"),
    Case("perception eval", "--seed not an integer", E + " --seed x"),
    *family(
        "perception eval",
        E + " --config {d}/c.toml",
        [
            ("lit_deg 0", "lit_deg = 0.0\n"),
            ("dark_deg below lit_deg", "lit_deg = 100.0\ndark_deg = 50.0\n"),
            ("dark_deg 180", "dark_deg = 180.0\n"),
            ("samples_per_state 0", "samples_per_state = 0\n"),
            ("grid axis empty", "[grid]\nelevation_deg = []\n"),
        ],
    ),
    Case("perception eval", "--workers -1", E + " --workers -1"),
    Case("perception eval", "--scheduler with the local engine", E + " --scheduler tcp://h:1"),
    Case(
        "perception eval",
        "camera 64 x 64",
        E + " --config {d}/c.toml",
        cfg("[scene.camera]\nwidth = 64\nheight = 64\n"),
    ),
    Case("perception eval", "unknown key", E + " --config {d}/c.toml", cfg("epochs = 3\n")),
    Case("perception eval", "--out is a file", "perception eval --out {d}/c.toml", cfg("")),
    Case("perception eval", "--seed of the model's selection (validation)", E + " --seed 7002"),
    Case("perception eval", "test set too small (one seed)", E + " --seed 9101"),
    *family(
        "perception eval",
        E + " --config {d}/c.toml",
        [
            ("test set below min_well_lit", "min_well_lit = 5000\n"),
            ("root_seeds repeated", "root_seeds = [9101, 9101]\n"),
            ("root_seeds empty", "root_seeds = []\n"),
            ("n_boot 10", "n_boot = 10\n"),
            ("level 1", "level = 1.0\n"),
        ],
    ),
    Case(
        "perception eval",
        "--model selection seeds malformed",
        E + " --model {d}/m.safetensors",
        {},
        weights(meta={"provenance": json.dumps({"selection_root_seeds": "7001"})}),
    ),
    # ------------------------------------------------------------- perception record-selection
    Case(
        "perception record-selection",
        "no --seed",
        "perception record-selection --model {d}/m.safetensors",
        {},
        weights(),
    ),
    Case(
        "perception record-selection",
        "--model missing",
        "perception record-selection --model {d}/none.safetensors --seed 7",
    ),
    Case(
        "perception record-selection",
        "--model not a weights file",
        "perception record-selection --model {d}/m.safetensors --seed 7",
        {"m.safetensors": "{}"},
    ),
    Case(
        "perception record-selection",
        "--seed negative",
        "perception record-selection --model {d}/m.safetensors --seed -3",
        {},
        weights(),
    ),
    Case(
        "perception record-selection",
        "--model a symbolic link",
        "perception record-selection --model {d}/link.safetensors --seed 7",
        {},
        lambda c: (
            _weights(c.d / "m.safetensors"),
            (c.d / "link.safetensors").symlink_to(c.d / "m.safetensors"),
        ),
    ),
    # ------------------------------------------------------------------------- envelope fit
    Case("envelope fit", "--form not a choice", F + " --form cubic"),
    Case("envelope fit", "--holdout not a number", F + " --holdout half"),
    Case("envelope fit", "--data missing", "envelope fit --data {d}/none --out {d}/out"),
    Case("envelope fit", "--data a file", "envelope fit --data {d}/c.toml --out {d}/out", cfg("")),
    Case(
        "envelope fit",
        "--data without a manifest",
        "envelope fit --data {d}/ds --out {d}/out",
        {},
        mkdirs("ds"),
    ),
    Case(
        "envelope fit",
        "--data a render dataset (no errors)",
        "envelope fit --data {render} --out {d}/out",
    ),
    Case(
        "envelope fit",
        "--data shard damaged",
        "envelope fit --data {d}/ds --out {d}/out",
        {},
        copy_measure(flip("shard-00000.parquet")),
    ),
    Case("envelope fit", "--holdout 2", F + " --holdout 2"),
    Case("envelope fit", "--holdout -0.1", F + " --holdout -0.1"),
    Case("envelope fit", "--margin -1", F + " --margin -1"),
    Case("envelope fit", "--estimator unknown", F + " --estimator median"),
    Case("envelope fit", "--estimator twice", F + " --estimator max max"),
    Case("envelope fit", "--coords unknown", F + " --coords x0 x9"),
    Case("envelope fit", "--coords repeated", F + " --coords x0 x0"),
    Case("envelope fit", "--quantile-level 2", F + " --quantile-level 2"),
    Case("envelope fit", "--bound-confidence 1", F + " --bound-confidence 1"),
    Case(
        "envelope fit",
        "--calibration-sun-edges-deg decreasing",
        F + " --calibrate --calibration-sun-edges-deg 120 60",
    ),
    Case("envelope fit", "unknown key", F + " --config {d}/c.toml", cfg("solver = 1\n")),
    Case("envelope fit", "config is binary", F + " --config {d}/c.toml", cfg(BINARY)),
    Case(
        "envelope fit",
        "--out is the --data directory",
        "envelope fit --data {d}/ds --out {d}/ds",
        {},
        copy_measure(lambda ds: None),
    ),
    Case(
        "envelope fit", "--out is a file", "envelope fit --data {measure} --out {d}/c.toml", cfg("")
    ),
    # ------------------------------------------------------------------------ envelope show
    Case("envelope show", "no file", "envelope show"),
    Case("envelope show", "file missing", "envelope show {d}/none.json"),
    Case("envelope show", "a directory", "envelope show {d}"),
    *family(
        "envelope show",
        "envelope show {d}/env.json",
        [
            ("binary file", envelope(raw=BINARY)),
            ("not JSON", envelope(raw="{'Q': 1}")),
            ("a JSON list", envelope(raw="[1, 2]")),
            ("kind cubic", envelope({"kind": "cubic"})),
            ("Q missing", envelope(raw='{"kind": "quadratic", "state_dim": 6, "b": [0], "c": 0}')),
            ("b a scalar", envelope({"b": 0.5})),
            ("b of 5 values", envelope({"b": [0.0] * 5})),
            ("Q ragged", envelope({"Q": [[1.0]] + [[0.0] * 6] * 5})),
            ("Q of strings", envelope({"Q": [["1"] * 6] * 6})),
            ("c a boolean", envelope({"c": True})),
            ("c a list", envelope({"c": [1.0]})),
            ("fit a number", envelope({"fit": 3})),
            ("provenance a list", envelope({"provenance": [1]})),
            ("estimator a list", envelope({"estimator": ["max"]})),
            ("state_dim the string 6", envelope({"state_dim": "6"})),
            ("state_dim 3 with 6 x 6 Q", envelope({"state_dim": 3})),
            ("state_dim 10^9", envelope({"state_dim": 10**9})),
            (
                "Q entries 1e308",
                envelope({"Q": [[1e308 if i == j else 0.0 for j in range(6)] for i in range(6)]}),
            ),
            (
                "c NaN",
                envelope(
                    raw=json.dumps(
                        {
                            **json.loads((REPO / "data" / "envelope_default.json").read_text()),
                            "c": float("nan"),
                        }
                    )
                ),
            ),
            (
                "Q not symmetric",
                envelope(
                    {
                        "Q": [
                            [1.0 if i == j else (0.5 if j == i + 1 else 0.0) for j in range(6)]
                            for i in range(6)
                        ]
                    }
                ),
            ),
            (
                "Q not PSD",
                envelope({"Q": [[-1.0 if i == j else 0.0 for j in range(6)] for i in range(6)]}),
            ),
        ],
    ),
    # -------------------------------------------------------------------------- plan dubins
    Case("plan dubins", "no --out", "plan dubins"),
    Case("plan dubins", "--gamma negative", D + " --gamma -1"),
    Case("plan dubins", "--gamma NaN", D + " --gamma nan"),
    Case("plan dubins", "--gamma 1e300", D + " --gamma 1e300"),
    Case("plan dubins", "--gamma not a number", D + " --gamma wide"),
    Case("plan dubins", "--rollouts 0", D + " --rollouts 0"),
    Case("plan dubins", "--rollouts 10^12", D + " --rollouts 1000000000000"),
    Case("plan dubins", "--rollouts not an integer", D + " --rollouts 1e4"),
    *family(
        "plan dubins",
        D + " --config {d}/c.toml",
        [
            ("T 0", "[scenario]\nT = 0\n"),
            ("dt 0", "[scenario]\ndt = 0.0\n"),
            ("btr eps negative", "[scenario.btr]\neps = -0.4\n"),
            ("lipschitz unknown", '[scenario.btr]\nlipschitz = "fast"\n'),
            ("light of 3 values", "[scenario]\nlight = [1.0, 0.0, 0.0]\n"),
            (
                "Q not PSD",
                (
                    "[scenario]\nQ = [[-1.0, 0, 0, 0, 0, 0], [0, 1.0, 0, 0, 0, 0], "
                    "[0, 0, 1.0, 0, 0, 0], [0, 0, 0, 1.0, 0, 0], [0, 0, 0, 0, 1.0, 0], "
                    "[0, 0, 0, 0, 0, 1.0]]\n"
                ),
            ),
            ("R singular", "[scenario]\nR = [[0.0, 0.0], [0.0, 0.1]]\n"),
            ("v_max 0", "[scenario]\nv_max = 0.0\n"),
            ("unknown key", "horizon = 5\n"),
            ("config is binary", BINARY),
        ],
    ),
    Case("plan dubins", "config is a directory", D + " --config {d}"),
    Case("plan dubins", "--out is a file", "plan dubins --out {d}/c.toml", cfg("")),
    # ---------------------------------------------------------------------- plan rendezvous
    Case("plan rendezvous", "no --out", "plan rendezvous"),
    Case("plan rendezvous", "--lambda-obs negative", Z + " --lambda-obs -1"),
    Case("plan rendezvous", "--lambda-obs 1e300", Z + " --lambda-obs 1e300"),
    Case("plan rendezvous", "--lambda-obs inf", Z + " --lambda-obs inf"),
    Case("plan rendezvous", "--rollouts 0", Z + " --rollouts 0"),
    Case("plan rendezvous", "--rollouts 10^12", Z + " --rollouts 1000000000000"),
    Case("plan rendezvous", "--seed negative", Z + " --seed -3"),
    Case("plan rendezvous", "--envelope missing", Z + " --envelope {d}/none.json"),
    Case("plan rendezvous", "--envelope a directory", Z + " --envelope {d}"),
    *family(
        "plan rendezvous",
        Z + " --envelope {d}/env.json",
        [
            ("--envelope not JSON", envelope(raw="nope")),
            ("--envelope b a scalar", envelope({"b": 0.5})),
            ("--envelope fit a number", envelope({"fit": 1})),
            (
                "--envelope Q 1e308",
                envelope({"Q": [[1e308 if i == j else 0.0 for j in range(6)] for i in range(6)]}),
            ),
            (
                "--envelope in 3 coordinates",
                envelope(
                    {"state_dim": 3, "Q": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]], "b": [0.0] * 3}
                ),
            ),
            ("--envelope state_dim the string 6", envelope({"state_dim": "6"})),
        ],
    ),
    *family(
        "plan rendezvous",
        Z + " --config {d}/c.toml",
        [
            ("scenario key unknown", "[scenario]\norbit = 1\n"),
            ("scvx key unknown", "[scvx]\nsolver = 1\n"),
            ("scenario x0 of 3 values", "[scenario]\nx0 = [7.0, 20.0, 10.0]\n"),
            ("scenario nodes 1", "[scenario]\nnodes = 1\n"),
            ("scenario dt negative", "[scenario]\ndt = -2.0\n"),
            (
                "scenario start inside the keep-out sphere",
                "[scenario]\nx0 = [1.0, 1.0, 1.0, 0.0, 0.0, 0.0]\n",
            ),
            ("envelope from the config missing", 'envelope = "none.json"\n'),
        ],
    ),
    Case("plan rendezvous", "--out is a file", "plan rendezvous --out {d}/c.toml", cfg("")),
    # ----------------------------------------------------------------------------- pipeline
    Case("pipeline", "no --out", "pipeline"),
    Case("pipeline", "--from not a stage", P + " --from fit"),
    Case("pipeline", "--workers not an integer", P + " --workers x"),
    Case("pipeline", "config missing", P + " --config {d}/none.toml"),
    Case("pipeline", "config is binary", P + " --config {d}/c.toml", cfg(BINARY)),
    Case("pipeline", "config is a directory", P + " --config {d}"),
    *family(
        "pipeline",
        P + " --config {d}/c.toml",
        [
            ("unknown key", "stages = 3\n"),
            ("unknown measure key", "[measure]\nsamples = 3\n"),
            ("measure samples_per_state 0", "[measure]\nsamples_per_state = 0\n"),
            ("measure grid kind unknown", '[measure.grid]\nkind = "polar"\n'),
            ("plan lambda_obs negative", "[plan]\nlambda_obs = [-1.0]\n"),
            ("evaluate mode unknown", '[evaluate]\nmode = "fast"\n'),
            ("evaluate replan_interval 0", "[evaluate]\nreplan_interval = 0\n"),
            ("camera fov 180", "[scene.camera]\nfov_deg = 180.0\n"),
        ],
    ),
    Case("pipeline", "--workers -1", P + " --workers -1"),
    Case("pipeline", "engine unknown", P + " --config {d}/c.toml", cfg('engine = "gpu"\n')),
    Case("pipeline", "--out is a file", "pipeline --out {d}/c.toml", cfg("")),
    Case(
        "pipeline",
        "model missing, a summary.json of the user's in --out",
        P + " --config {d}/c.toml",
        cfg('model = "none.safetensors"\n'),
        mkdirs("out", files={"out/summary.json": '{"mine": true}'}),
    ),
    Case(
        "pipeline",
        "unknown key, the user's notes in --out/report",
        P + " --config {d}/c.toml",
        cfg("stages = 3\n"),
        mkdirs("out/report", files={"out/report/my_notes.md": "notes"}),
    ),
    Case(
        "pipeline",
        "bad config, --out/report a symlink to the user's folder",
        P + " --config {d}/c.toml",
        cfg("[measure]\nsamples_per_state = 0\n"),
        symlinked_report,
    ),
]


# ----------------------------------------------------------------------------- target cases
WING = REPO / "data" / "target" / "single_wing"
WING_SCENE = (
    f'[scene]\ntarget = "{WING}/single_wing.obj"\ntarget_keypoints = "{WING}/keypoints.json"\n'
)
MEASURE_SMOKE = (REPO / "data" / "configs" / "measure_smoke.toml").read_text()
B = "perception build --config {d}/c.toml --out {d}/out"


BUILD_RECORD = checked_json({"format": "eatraj-build/1", "config_hash": "0" * 64, "config": {}})
"""A build record as ``perception build`` writes it (its checksum intact), of another build."""


def linked_record(link: str) -> Callable[[Ctx], None]:
    """Setup: ``{d}/<link>`` (its folders made) is a symbolic link to ``{d}/elsewhere.json``, a
    record whose checksum is intact (a link is refused for what it is, not for its content)."""

    def setup(c: Ctx) -> None:
        (c.d / "elsewhere.json").write_text(BUILD_RECORD)
        (c.d / link).parent.mkdir(parents=True)
        (c.d / link).symlink_to(c.d / "elsewhere.json")

    return setup


def target_config(scene: str, files: dict[str, str] | None = None) -> Callable[[Ctx], None]:
    """Write ``c.toml`` (the smoke render config plus ``[scene]`` lines, ``{d}`` replaced by the
    case folder) and ``files`` into the case folder."""

    def setup(c: Ctx) -> None:
        for name, text in (files or {}).items():
            (c.d / name).write_text(text)
        (c.d / "c.toml").write_text(SMOKE + "\n[scene]\n" + scene.replace("{d}", str(c.d)))

    return setup


def far_keypoints() -> str:
    data = json.loads((WING / "keypoints.json").read_text())
    data["keypoints"][3]["position"] = [0.0, 0.0, 3.0]
    return json.dumps(data)


TARGET_CASES: list[Case] = [
    *family(
        "render",
        R,
        [
            (
                "target of an unknown format",
                target_config('target = "{d}/t.stl"\n', {"t.stl": "solid x\n"}),
            ),
            ("target file missing", target_config('target = "{d}/none.obj"\n')),
            (
                "target mesh without faces",
                target_config('target = "{d}/t.obj"\n', {"t.obj": "v 0 0 0\nv 1 0 0\nv 0 1 0\n"}),
            ),
            (
                "target keypoints file missing",
                target_config(
                    f'target = "{WING}/single_wing.obj"\ntarget_keypoints = "{{d}}/none.json"\n'
                ),
            ),
            (
                "target primitives without keypoints",
                target_config(
                    'target = "{d}/t.json"\n',
                    {"t.json": '{"name": "x", "parts": [], "keypoints": []}'},
                ),
            ),
            (
                "target keypoint far from the surface",
                target_config(
                    f'target = "{WING}/single_wing.obj"\ntarget_keypoints = "{{d}}/kp.json"\n',
                    {"kp.json": far_keypoints()},
                ),
            ),
            (
                "target scale degenerate (mm on a metre mesh)",
                target_config(f'target = "{WING}/single_wing.obj"\ntarget_units = "mm"\n'),
            ),
            (
                "target units unknown",
                target_config(f'target = "{WING}/single_wing.obj"\ntarget_units = "inch"\n'),
            ),
        ],
    ),
    Case("measure", "model trained on another target", M, cfg(MEASURE_SMOKE + WING_SCENE)),
    Case(
        "perception eval",
        "model trained on another target",
        E + " --config {d}/c.toml",
        cfg(WING_SCENE),
    ),
    Case(
        "pipeline", "model trained on another target", P + " --config {d}/c.toml", cfg(WING_SCENE)
    ),
    Case("perception build", "no --out", "perception build --config {d}/c.toml"),
    Case(
        "perception build",
        "config missing",
        "perception build --config {d}/none.toml --out {d}/out",
    ),
    *family(
        "perception build",
        B,
        [
            ("no phases", "workers = 0\n"),
            ("unknown phase key", '[[phases]]\nname = "a"\nepochs = 3\n'),
            ("phase name with a slash", '[[phases]]\nname = "a/b"\n'),
            ("two phases of one name", '[[phases]]\nname = "a"\n[[phases]]\nname = "a"\n'),
            ("phase render config missing", '[[phases]]\nname = "a"\nrender = "none.toml"\n'),
            (
                "unknown render option in a phase",
                '[[phases]]\nname = "a"\n[phases.render_options]\ncolour = 1\n',
            ),
            (
                "training seed is an eval seed",
                '[[phases]]\nname = "a"\n[phases.render_options]\nroot_seed = 9101\n',
            ),
            (
                "selection seed is an eval seed",
                'selection_seeds = [9101]\n[[phases]]\nname = "a"\n',
            ),
            ("selection seeds not a list", 'selection_seeds = "x"\n[[phases]]\nname = "a"\n'),
            ("negative selection seed", 'selection_seeds = [-1]\n[[phases]]\nname = "a"\n'),
            (
                "eval seed the init model was selected on",
                f'[[phases]]\nname = "a"\ninit = "{REPO}/data/models/keypoint_cnn.safetensors"\n'
                "[eval_options]\nroot_seeds = [7001]\n",
            ),
            ("target of an unknown format", '[scene]\ntarget = "t.stl"\n[[phases]]\nname = "a"\n'),
        ],
    ),
    Case(
        "perception build",
        "--out holds other files",
        B,
        cfg('[[phases]]\nname = "a"\n'),
        mkdirs("out", files={"out/notes.md": "mine"}),
    ),
    Case(
        "perception build",
        "--out/build.json damaged (one value edited)",
        B,
        cfg('[[phases]]\nname = "a"\n'),
        mkdirs(
            "out", files={"out/build.json": BUILD_RECORD.replace('"config": {}', '"config": 1')}
        ),
    ),
    Case(
        "perception build",
        "--out/build.json a symlink to a build record",
        B,
        cfg('[[phases]]\nname = "a"\n'),
        linked_record("out/build.json"),
    ),
    Case(
        "pipeline",
        "--out/measure/stage.json a symlink to a record",
        P + " --config {d}/c.toml",
        cfg('model = "none.safetensors"\n'),
        linked_record("out/measure/stage.json"),
    ),
    Case(
        "pipeline",
        "evaluate loop filter_noise unknown",
        P + " --config {d}/c.toml",
        cfg('[evaluate.loop]\nfilter_noise = "tiny"\n'),
    ),
    Case(
        "pipeline",
        "evaluate loop filter_noise calibrated with the Luenberger observer",
        P + " --config {d}/c.toml",
        cfg('[evaluate.loop]\nestimator = "luenberger"\nfilter_noise = "calibrated"\n'),
    ),
]
CASES += TARGET_CASES


# ------------------------------------------------------------------------------------ running
def _digests(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _normalise(text: str, ctx: Ctx) -> str:
    for path, name in (
        (ctx.d, "<case>"),
        (ctx.render, "<render>"),
        (ctx.measure, "<measure>"),
        (ctx.noimages, "<noimages>"),
        (REPO, "<repo>"),
    ):
        text = text.replace(str(path), name)
    text = re.sub(r"\(known keys: [^)]*\)", "(known keys: ...)", text)
    return re.sub(r"\b[0-9a-f]{12,64}\b", "<hash>", text)


@pytest.fixture(scope="module")
def shared(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The read-only inputs of the cases: a render set, one without images, a measurement set."""
    root = tmp_path_factory.mktemp("shared")
    made = {}
    for name, text in (
        ("render", TINY_RENDER),
        ("noimages", TINY_RENDER.replace("workers = 0\n", "workers = 0\nkeep_images = false\n")),
        ("measure", TINY_MEASURE),
    ):
        config = root / f"{name}.toml"
        config.write_text(text)
        command = "measure" if name == "measure" else "render"
        assert main([command, "--config", str(config), "--out", str(root / name)]) == 0
        made[name] = root / name
    return made


def _run_case(case: Case, ctx: Ctx, capsys: pytest.CaptureFixture[str]) -> dict[str, object]:
    ctx.d.mkdir(parents=True)
    for name, content in case.files.items():
        path = ctx.d / name
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)
    if case.setup is not None:
        case.setup(ctx)
    argv = shlex.split(
        case.argv.format(
            d=ctx.d, render=ctx.render, measure=ctx.measure, noimages=ctx.noimages, repo=REPO
        )
    )
    before = snapshot(ctx.d)
    shared_before = {p: _digests(p) for p in (ctx.render, ctx.measure, ctx.noimages)}
    if case.hold_lock:
        with directory_lock(ctx.d / case.hold_lock):
            rc, _, err = run_cli(argv, capsys)
    else:
        rc, _, err = run_cli(argv, capsys)
    unchanged = snapshot(ctx.d) == before and shared_before == {
        p: _digests(p) for p in shared_before
    }
    text = " / ".join(err)
    ok = (
        rc == 1
        and len(err) == 1
        and err[0].startswith("eatraj")
        and "Traceback" not in text
        and "internal error" not in text
        and unchanged
    )
    return {
        "rc": rc,
        "lines": len(err),
        "message": _normalise(text, ctx),
        "unchanged": unchanged,
        "ok": ok,
    }


def _table(results: list[tuple[Case, dict[str, object] | None]]) -> str:
    counts = {c: sum(1 for case, _ in results if case.command == c) for c in COMMANDS}
    run = [r for _, r in results if r is not None]
    lines = [
        "# Bad inputs: one line, exit 1, nothing written, nothing of the user's changed",
        "",
        "Generated by `tests/test_bad_inputs.py` (regenerate with",
        "`EATRAJ_WRITE_BAD_INPUTS=1 .venv/bin/python -m pytest tests/test_bad_inputs.py`; the",
        "default test run fails when this file and the results differ). Every case runs",
        "`eatraj.cli.main(argv)` in its own folder; it passes when the exit code is 1, stderr is",
        "exactly one line, with no traceback and no internal error, and no file under the case's",
        "folder (its inputs and `--out`) or of the shared datasets changed. Paths are shown as",
        "`<case>` (the case's folder), `<render>`, `<noimages>`, `<measure>` (the shared tiny",
        "datasets) and `<repo>`; hex digests as `<hash>`, lists of known config keys as `...`.",
        "",
        f"{len(results)} cases over {len(COMMANDS)} subcommands ("
        + ", ".join(f"{c}: {n}" for c, n in counts.items())
        + f"); {sum(1 for r in run if r['ok'])} of {len(run)} run pass, "
        f"{len(results) - len(run)} excluded.",
        "",
        "| # | command | bad input | exit | stderr lines | unchanged | message |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for i, (case, r) in enumerate(results, 1):
        if r is None:
            row = [str(i), case.command, case.name, "-", "-", "-", f"excluded: {case.excluded}"]
        else:
            row = [
                str(i),
                case.command,
                case.name,
                str(r["rc"]),
                str(r["lines"]),
                "yes" if r["unchanged"] else "NO",
                f"`{r['message']}`",
            ]
        lines.append("| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |")
    return "\n".join(lines) + "\n"


def test_bad_inputs_table(shared, tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.setattr(DaskEngine, "connect_timeout_s", 0.5)
    names = [(c.command, c.name) for c in CASES]
    assert len(set(names)) == len(names), "case names must be distinct"
    assert {c.command for c in CASES} == set(COMMANDS)
    assert len(CASES) >= 149
    results = []
    for i, case in enumerate(CASES, 1):
        if case.excluded:
            results.append((case, None))
            continue
        ctx = Ctx(
            tmp_path / f"case-{i:03d}", shared["render"], shared["measure"], shared["noimages"]
        )
        results.append((case, _run_case(case, ctx, capsys)))
    table = _table(results)
    if os.environ.get(WRITE_ENV) == "1":
        TABLE.write_text(table)
    failed = [f"{c.command} / {c.name}: {r}" for c, r in results if r is not None and not r["ok"]]
    assert not failed, "\n".join(failed)
    assert TABLE.is_file() and TABLE.read_text() == table, (
        f"{TABLE} differs from the results; regenerate it with {WRITE_ENV}=1"
    )
