"""Reliability (issue 14): checked reads, concurrency, nothing written before the checks pass,
validation of cameras, weights, envelopes and checkpoints, size limits, one-line CLI errors and
Dask TLS. Each test shows one class of faults or bad inputs of the issue."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from _tiny_data import (
    TINY_RENDER,
    cli_argv,
    dead_pid,
    render_tiny,
    rewrite_manifest_sha,
    run_cli,
    snapshot,
)
from safetensors.torch import save_file

from eatraj.limits import check_rollouts
from envelope.envelope_file import envelope_from_dict
from perception.network import KeypointNet
from perception.weights import ModelInfo, load_weights, read_info, save_weights
from render.camera import Intrinsics
from render.engines import DaskEngine
from render.grids import GridConfig, states_from_grid
from render.job import load_images, read_rows
from render.limits import ALLOW_LARGE_ENV
from render.manifest import directory_lock, remove_dead_temporaries
from render.target import load_target


def _flip(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x55
    path.write_bytes(bytes(data))


def test_damaged_shard_is_refused_in_one_line_and_rerun_remakes_it(tmp_path, capsys) -> None:
    ds = render_tiny(tmp_path / "ds", capsys)
    before = snapshot(ds)
    reference = read_rows(ds)
    shard = ds / "shard-00001.parquet"
    _flip(shard, len(shard.read_bytes()) // 2)
    with pytest.raises(ValueError, match=r"shard-00001\.parquet is damaged"):
        read_rows(ds)
    rc, _, err = run_cli(["perception", "train", "--data", ds, "--out", tmp_path / "t"], capsys)
    assert rc == 1 and len(err) == 1 and "shard-00001.parquet is damaged" in err[0]
    assert not (tmp_path / "t").exists()
    # Re-running the job re-makes exactly the damaged shard, byte-identical.
    rc, out, _ = run_cli(["render", "--config", tmp_path / "ds.toml", "--out", ds], capsys)
    assert rc == 0 and "(1 written now)" in out
    after = snapshot(ds)
    assert {k: v for k, v in after.items() if k != "manifest.json"} == {
        k: v for k, v in before.items() if k != "manifest.json"
    }
    pd.testing.assert_frame_equal(read_rows(ds), reference)


def test_images_are_checked_confined_and_decoded_in_one_line(tmp_path, capsys) -> None:
    ds = render_tiny(tmp_path / "ds", capsys)
    rows = read_rows(ds)
    images = ds / "shard-00000.images.npz"
    original = images.read_bytes()
    _flip(images, 100)
    with pytest.raises(ValueError, match=r"shard-00000\.images\.npz is damaged"):
        load_images(ds, rows)
    # A file whose checksum was recorded but is no zip: one line, no BadZipFile traceback.
    garbage = b"PK\x03\x04 not really a zip archive" * 10
    images.write_bytes(garbage)
    rewrite_manifest_sha(ds, 0, "images_sha256", garbage)
    with pytest.raises(ValueError, match="not a readable image file"):
        load_images(ds, rows)
    rc, _, err = run_cli(["perception", "train", "--data", ds, "--out", tmp_path / "t"], capsys)
    assert rc == 1 and len(err) == 1 and "not a readable image file" in err[0]
    images.write_bytes(original)
    rewrite_manifest_sha(ds, 0, "images_sha256", original)
    assert load_images(ds, rows).shape == (6, 128, 128, 3)
    # References outside the dataset's own image files are refused, whatever the checksums.
    (tmp_path / "x.npz").write_bytes(original)
    shard = ds / "shard-00000.parquet"
    frame = pd.read_parquet(shard)
    frame["image_file"] = "../x.npz"
    frame.to_parquet(shard, index=False)
    rewrite_manifest_sha(ds, 0, "sha256", shard.read_bytes())
    with pytest.raises(ValueError, match="'../x.npz', which is not an image file"):
        load_images(ds, read_rows(ds))


def test_resume_removes_only_dead_temporaries_of_this_program(tmp_path, capsys) -> None:
    ds = render_tiny(tmp_path / "ds", capsys)
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        dead = ds / f".tmp-shard-00000.parquet.{dead_pid()}"
        alive = ds / f".tmp-shard-00001.parquet.{live.pid}"
        user = ds / ".tmp-my-notes.txt"
        for path in (dead, alive, user):
            path.write_text("x")
        rc, _, _ = run_cli(["render", "--config", tmp_path / "ds.toml", "--out", ds], capsys)
        assert rc == 0
        assert not dead.exists() and alive.exists() and user.exists()
        assert remove_dead_temporaries(ds) == []
    finally:
        live.kill()
        live.wait()
    assert remove_dead_temporaries(ds) == [alive]


def test_second_job_into_the_same_directory_is_refused(tmp_path, capsys) -> None:
    ds = render_tiny(tmp_path / "ds", capsys)
    before = snapshot(ds)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import fcntl, os, sys, time\n"
            f"fd = os.open({str(ds)!r}, os.O_RDONLY)\n"
            "fcntl.flock(fd, fcntl.LOCK_EX)\n"
            "print('locked', flush=True)\n"
            "time.sleep(60)\n",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        rc, _, err = run_cli(["render", "--config", tmp_path / "ds.toml", "--out", ds], capsys)
        assert rc == 1 and len(err) == 1 and "is in use by another job" in err[0]
        assert snapshot(ds) == before
    finally:
        holder.kill()
        holder.wait()
    # The lock dies with its process: the next run goes ahead (nothing to do).
    rc, out, _ = run_cli(["render", "--config", tmp_path / "ds.toml", "--out", ds], capsys)
    assert rc == 0 and "(0 written now)" in out
    # A refused job into a new directory leaves no directory behind.
    fresh = tmp_path / "a" / "b"
    with pytest.raises(RuntimeError), directory_lock(fresh):
        raise RuntimeError("refused")
    assert not (tmp_path / "a").exists()
    with directory_lock(fresh):
        with pytest.raises(ValueError, match="in use"), directory_lock(fresh):
            pass


def test_two_concurrent_jobs_into_one_directory_lose_nothing(tmp_path, capsys) -> None:
    config = tmp_path / "c.toml"
    config.write_text(TINY_RENDER.replace("samples_per_state = 2", "samples_per_state = 20"))
    reference = tmp_path / "reference"
    assert run_cli(["render", "--config", config, "--out", reference], capsys)[0] == 0
    out = tmp_path / "shared"
    command = cli_argv("render", "--config", config, "--out", out)
    procs = [subprocess.Popen(command, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    for rc, err in results:
        errors = [line for line in err.splitlines() if "error" in line]
        assert rc == 0 or (rc == 1 and len(errors) == 1 and "in use by another job" in errors[0])
    assert any(rc == 0 for rc, _ in results)
    pd.testing.assert_frame_equal(read_rows(out), read_rows(reference))
    assert {k: v for k, v in snapshot(out).items() if k != "manifest.json"} == {
        k: v for k, v in snapshot(reference).items() if k != "manifest.json"
    }


def test_engine_is_checked_before_the_manifest_is_written(tmp_path, capsys, monkeypatch) -> None:
    config = tmp_path / "c.toml"
    config.write_text((Path(__file__).parents[1] / "data/configs/render_smoke.toml").read_text())
    out = tmp_path / "out"
    cases = [
        (["--scheduler", "tcp://127.0.0.1:9"], "--scheduler needs --engine dask"),
        (["--engine", "dask", "--scheduler", "nonsense"], "is not tcp://HOST:PORT"),
        (["--engine", "dask", "--scheduler", "tcp://127.0.0.1:1"], "cannot reach the Dask"),
    ]
    monkeypatch.setattr(DaskEngine, "connect_timeout_s", 0.5)
    for extra, message in cases:
        rc, _, err = run_cli(["render", "--config", config, "--out", out, *extra], capsys)
        assert rc == 1 and len(err) == 1 and message in err[0], err
        assert not out.exists()
    rc, _, err = run_cli(["render", "--config", config, "--out", out, "--workers", "0"], capsys)
    assert rc == 0, err


def test_camera_intrinsics_are_validated(tmp_path, capsys) -> None:
    for bad, message in [
        ({"width": 0}, "width must be in 1..16384"),
        ({"height": -5}, "height must be in 1..16384"),
        ({"fov_deg": 0.0}, "fov_deg must be in"),
        ({"fov_deg": 180.0}, "fov_deg must be in"),
        ({"near": 0.0}, "0 < near < far"),
        ({"near": 5.0, "far": 1.0}, "0 < near < far"),
    ]:
        with pytest.raises(ValueError, match=message):
            Intrinsics(**bad)
    config = tmp_path / "c.toml"
    config.write_text("[scene.camera]\nheight = -5\n")
    rc, _, err = run_cli(["render", "--config", config, "--out", tmp_path / "o"], capsys)
    assert rc == 1 and err == [
        "eatraj render: error: scene.camera: height must be in 1..16384 pixels, got -5"
    ]
    # In a real process: exit 1 and the one line, not PyBullet's std::bad_alloc abort (134).
    proc = subprocess.run(
        cli_argv("render", "--config", config, "--out", tmp_path / "o"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1 and proc.stderr.strip().splitlines() == err
    assert not (tmp_path / "o").exists()


def _weights(path: Path, meta_change: dict[str, str], n_keypoints: int = 3) -> Path:
    net = KeypointNet(n_keypoints)
    save_weights(
        path, net, ModelInfo("keypoint-cnn-v1", tuple("abcdefghijk"[:n_keypoints]), (128, 128))
    )
    tensors = {k: v.contiguous() for k, v in net.state_dict().items()}
    meta = {
        "format": "eatraj-keypoint-weights",
        "architecture": "keypoint-cnn-v1",
        "keypoints": json.dumps(list("abcdefghijk"[:n_keypoints])),
        "image_size": "[128, 128]",
        "provenance": "{}",
        **meta_change,
    }
    save_file(tensors, str(path), metadata=meta)
    return path


def test_weights_metadata_is_type_and_bound_checked(tmp_path) -> None:
    cases = {
        "image_size": ({"image_size": "[128]"}, "'image_size' must be"),
        "image_size_str": ({"image_size": '"[128, 128]"'}, "'image_size' must be"),
        "provenance": ({"provenance": "[1, 2]"}, "'provenance' must be a JSON object"),
        "keypoints": ({"keypoints": "[1, 2, 3]"}, "'keypoints' must be a list of names"),
        "huge": ({"keypoints": json.dumps([f"k{i}" for i in range(10**6)])}, "1..256 distinct"),
    }
    for name, (change, message) in cases.items():
        path = _weights(tmp_path / f"{name}.safetensors", change)
        with pytest.raises(ValueError, match=message):
            read_info(path)
    # The keypoints the caller needs are checked before the network is built.
    eleven = _weights(tmp_path / "eleven.safetensors", {}, n_keypoints=11)
    with pytest.raises(ValueError, match="the target model has 11"):
        load_weights(
            _weights(tmp_path / "three.safetensors", {}),
            expect_keypoints=tuple(load_target().keypoint_names),
        )
    with pytest.raises(ValueError, match="detects 11 keypoints, the target model has 3"):
        load_weights(eleven, expect_keypoints=tuple("abc"))
    # Non-finite weights are refused.
    net = KeypointNet(3)
    with torch.no_grad():
        next(net.parameters()).fill_(float("nan"))
    nan_path = tmp_path / "nan.safetensors"
    save_weights(nan_path, net, ModelInfo("keypoint-cnn-v1", tuple("abc"), (128, 128)))
    with pytest.raises(ValueError, match="non-finite weights"):
        load_weights(nan_path)


def test_measure_refuses_a_model_for_another_target_before_writing(tmp_path, capsys) -> None:
    model = _weights(tmp_path / "m.safetensors", {})
    config = Path(__file__).parents[1] / "data/configs/measure_smoke.toml"
    out = tmp_path / "out"
    rc, _, err = run_cli(["measure", "--config", config, "--model", model, "--out", out], capsys)
    assert rc == 1 and len(err) == 1 and "the target model has 11" in err[0]
    assert not out.exists()


def test_envelope_file_shapes_types_and_magnitudes(tmp_path) -> None:
    good = {
        "kind": "quadratic",
        "state_dim": 2,
        "Q": [[1.0, 0.0], [0.0, 1.0]],
        "b": [0.0, 0.0],
        "c": 0.1,
    }
    assert envelope_from_dict(good).state_dim == 2
    cases = [
        ({"b": 0.5}, "b \\(state_dim 2\\) must be an array of shape \\[2\\], got shape \\[\\]"),
        ({"fit": 3}, "fit must be a JSON object, got a number"),
        ({"Q": [[1e308, 0.0], [0.0, 1e308]]}, "at most 1e\\+12 in magnitude"),
        ({"c": 1e300}, "at most 1e\\+12"),
        ({"state_dim": "2"}, "state_dim must be an integer in 1..64, got '2'"),
        ({"Q": [[1.0, "x"], [0.0, 1.0]]}, "Q \\(state_dim 2\\) must be an array"),
        ({"Q": [[1.0], [0.0, 1.0]]}, "ragged|must be an array"),
        ({"c": True}, "c must be a number, got a boolean"),
        ({"estimator": ["max"]}, "estimator must be a string"),
    ]
    for change, message in cases:
        with pytest.raises(ValueError, match=message):
            envelope_from_dict({**good, **change})


def test_training_refuses_a_truncated_checkpoint_and_too_few_samples(tmp_path, capsys) -> None:
    ds = render_tiny(tmp_path / "ds", capsys)
    config = tmp_path / "train.toml"
    config.write_text(
        "epochs = 1\nbatch_size = 2\nholdout_fraction = 0.34\nmax_steps_per_epoch = 1\n"
    )
    run = tmp_path / "run"
    rc, _, err = run_cli(
        ["perception", "train", "--config", config, "--data", ds, "--out", run], capsys
    )
    assert rc == 0, err
    ckpt = run / "checkpoint.safetensors"
    ckpt.write_bytes(ckpt.read_bytes()[: len(ckpt.read_bytes()) // 3])
    config.write_text(config.read_text().replace("epochs = 1", "epochs = 2"))
    before = snapshot(run)
    rc, _, err = run_cli(
        ["perception", "train", "--config", config, "--data", ds, "--out", run], capsys
    )
    assert rc == 1 and len(err) == 1 and "is damaged or truncated" in err[0], err
    assert snapshot(run) == before
    # 4 training samples (one of 3 states held out) cannot fill a batch of 64.
    other = tmp_path / "other"
    rc, _, err = run_cli(["perception", "train", "--data", ds, "--out", other], capsys)
    assert rc == 1 and len(err) == 1 and "fewer than batch_size 64" in err[0]
    assert not other.exists()


def test_size_limits_refuse_before_anything_is_built(tmp_path, capsys, monkeypatch) -> None:
    axis = [float(v) for v in range(10, 1010)]
    with pytest.raises(ValueError, match="number of states is 1,000,000,000, above the limit"):
        states_from_grid(GridConfig(range_m=axis, azimuth_deg=axis, elevation_deg=axis))
    cases = [
        ("samples_per_state = 1000000000\n", "the job's rows"),
        ("[scene.camera]\nwidth = 16000\nheight = 16000\n", "rendered pixels per image"),
        ("shard_size = 100000\nsamples_per_state = 1000\n", "one shard's image bytes"),
    ]
    for text, message in cases:
        config = tmp_path / "c.toml"
        config.write_text(text)
        rc, _, err = run_cli(["render", "--config", config, "--out", tmp_path / "o"], capsys)
        assert rc == 1 and len(err) == 1 and message in err[0], err
        assert not (tmp_path / "o").exists()
    for argv, message in [
        (["plan", "dubins", "--rollouts", "1000000000000"], "rollouts is 1,000,000,000,000"),
        (["plan", "dubins", "--gamma", "1e300"], "gamma 1e+300 is above the limit"),
        (["plan", "rendezvous", "--lambda-obs", "1e300"], "lambda_obs 1e+300 is above"),
    ]:
        rc, _, err = run_cli([*argv, "--out", tmp_path / "p"], capsys)
        assert rc == 1 and len(err) == 1 and message in err[0], err
        assert not (tmp_path / "p").exists()
    # `eatraj --allow-large` lifts the grid limit for the command (the job then fails on its
    # first state, inside the target, not on its size).
    big = tmp_path / "big.toml"
    big.write_text(
        "[grid]\nrange_m = [0.1]\nazimuth_deg = ["
        + ", ".join(f"{0.3 * i:.1f}" for i in range(1000))
        + "]\nelevation_deg = ["
        + ", ".join(f"{-80 + 0.08 * i:.2f}" for i in range(2000))
        + "]\n"
    )
    rc, _, err = run_cli(["render", "--config", big, "--out", tmp_path / "o"], capsys)
    assert rc == 1 and "number of states is 2,000,000, above the limit" in err[0]
    rc, _, err = run_cli(
        ["--allow-large", "render", "--config", big, "--out", tmp_path / "o"], capsys
    )
    assert rc == 1 and len(err) == 1 and "inside the target" in err[0], err
    assert not (tmp_path / "o").exists() and ALLOW_LARGE_ENV not in os.environ
    monkeypatch.setenv(ALLOW_LARGE_ENV, "1")
    check_rollouts(10**12)
    assert states_from_grid(
        GridConfig(range_m=axis, azimuth_deg=axis[:10], elevation_deg=axis[:200])
    ).shape == (2_000_000, 6)


def test_command_line_errors_are_one_line_and_exit_1(tmp_path, capsys) -> None:
    cases = [
        ([], "eatraj: error: the following arguments are required: COMMAND"),
        (["bogus"], "eatraj: error: argument COMMAND: invalid choice: 'bogus'"),
        (["render"], "eatraj render: error: the following arguments are required: --out"),
        (["plan", "dubins", "--rollouts", "x", "--out", "o"], "invalid int value: 'x'"),
        (["envelope", "fit", "--form", "cubic"], "argument --form: invalid choice: 'cubic'"),
        (["render", "--out", "o", "--bogus"], "unrecognized arguments: --bogus"),
    ]
    for argv, message in cases:
        rc, _, err = run_cli(argv, capsys)
        assert rc == 1 and len(err) == 1 and message in err[0], (argv, err)
    assert run_cli(["--help"], capsys)[0] == 0
    binary = tmp_path / "b.toml"
    binary.write_bytes(bytes(range(128, 256)))
    rc, _, err = run_cli(["render", "--config", binary, "--out", tmp_path / "o"], capsys)
    assert rc == 1 and f"config file {binary} is not UTF-8 text" in err[0]
    rc, _, err = run_cli(["render", "--config", tmp_path, "--out", tmp_path / "o"], capsys)
    assert err == [f"eatraj render: error: --config: {tmp_path} is a directory, not a file"]
    rc, _, err = run_cli(["plan", "rendezvous", "--envelope", tmp_path, "--out", "o"], capsys)
    assert err == [
        f"eatraj plan rendezvous: error: --envelope: {tmp_path} is a directory, not a file"
    ]
    assert not (tmp_path / "o").exists()


def test_an_unexpected_exception_is_one_internal_error_line(tmp_path, capsys, monkeypatch) -> None:
    import eatraj.commands.render as render_command

    def broken(args):
        raise KeyError("a bug")

    monkeypatch.setattr(render_command, "handler", broken)
    rc, _, err = run_cli(["render", "--out", tmp_path / "o"], capsys)
    assert rc == 1 and err == ["eatraj render: internal error: KeyError: 'a bug'"]


def test_dask_tls_options_configure_the_client(tmp_path, capsys) -> None:
    import dask

    from eatraj.job_options import dask_tls

    config = tmp_path / "c.toml"
    config.write_text((Path(__file__).parents[1] / "data/configs/render_smoke.toml").read_text())
    pem = {name: tmp_path / f"{name}.pem" for name in ("ca", "cert", "key")}
    for path in pem.values():
        path.write_text("-----BEGIN CERTIFICATE-----\n")
    base = ["render", "--config", config, "--out", tmp_path / "o", "--engine", "dask"]
    tls = ["--tls-ca-file", pem["ca"], "--tls-cert", pem["cert"], "--tls-key", pem["key"]]
    for extra, message in [
        (["--scheduler", "tls://127.0.0.1:1", "--tls-ca-file", pem["ca"]], "--tls-cert missing"),
        (["--scheduler", "tcp://127.0.0.1:1", *tls], "must start with tls://"),
        (["--scheduler", "tls://127.0.0.1:1"], "give --tls-ca-file, --tls-cert and --tls-key"),
        (tls, "the TLS options apply to a remote --scheduler"),
    ]:
        rc, _, err = run_cli([*base, *extra], capsys)
        assert rc == 1 and len(err) == 1 and message in err[0], err
        assert not (tmp_path / "o").exists()

    class Args:
        tls_ca_file, tls_cert, tls_key = pem["ca"], pem["cert"], pem["key"]

    with dask_tls(Args()):
        assert dask.config.get("distributed.comm.tls.ca-file") == str(pem["ca"])
        assert dask.config.get("distributed.comm.require-encryption") is True
    assert dask.config.get("distributed.comm.tls.ca-file") is None


def _certificates(folder: Path) -> dict[str, Path]:
    """A CA and a certificate it signs for 127.0.0.1 (openssl)."""
    ca_key, ca, key, csr, cert = (
        folder / n for n in ("ca.key", "ca.pem", "k.pem", "c.csr", "c.pem")
    )
    run = lambda *a: subprocess.run(a, check=True, capture_output=True)  # noqa: E731
    run(
        "openssl",
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        ca_key,
        "-out",
        ca,
        "-days",
        "2",
        "-subj",
        "/CN=eatraj-test-ca",
    )
    run(
        "openssl",
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        key,
        "-out",
        csr,
        "-subj",
        "/CN=127.0.0.1",
    )
    ext = folder / "ext.cnf"
    ext.write_text("subjectAltName = IP:127.0.0.1\n")
    run(
        "openssl",
        "x509",
        "-req",
        "-in",
        csr,
        "-CA",
        ca,
        "-CAkey",
        ca_key,
        "-CAcreateserial",
        "-out",
        cert,
        "-days",
        "2",
        "-extfile",
        ext,
    )
    return {"ca": ca, "cert": cert, "key": key}


@pytest.mark.skipif(not Path("/usr/bin/openssl").exists(), reason="needs openssl")
def test_render_over_a_tls_scheduler_matches_the_local_engine(tmp_path, capsys) -> None:
    from dask.distributed import LocalCluster
    from distributed.security import Security

    pem = _certificates(tmp_path)
    security = Security(
        tls_ca_file=str(pem["ca"]),
        tls_scheduler_cert=str(pem["cert"]),
        tls_scheduler_key=str(pem["key"]),
        tls_worker_cert=str(pem["cert"]),
        tls_worker_key=str(pem["key"]),
        tls_client_cert=str(pem["cert"]),
        tls_client_key=str(pem["key"]),
        require_encryption=True,
    )
    config = tmp_path / "c.toml"
    config.write_text((Path(__file__).parents[1] / "data/configs/render_smoke.toml").read_text())
    with LocalCluster(
        n_workers=1,
        threads_per_worker=1,
        protocol="tls://",
        security=security,
        host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tls://")
        tls = ["--tls-ca-file", pem["ca"], "--tls-cert", pem["cert"], "--tls-key", pem["key"]]
        rc, _, err = run_cli(
            [
                "render",
                "--config",
                config,
                "--out",
                tmp_path / "tls",
                "--engine",
                "dask",
                "--scheduler",
                address,
                *tls,
            ],
            capsys,
        )
        assert rc == 0, err
        # Without the certificates the encrypted scheduler cannot be used.
        rc, _, err = run_cli(
            [
                "render",
                "--config",
                config,
                "--out",
                tmp_path / "plain",
                "--engine",
                "dask",
                "--scheduler",
                address,
            ],
            capsys,
        )
        assert rc == 1 and len(err) == 1
    rc, _, _ = run_cli(
        ["render", "--config", config, "--out", tmp_path / "local", "--workers", "0"], capsys
    )
    assert rc == 0
    tls_files = {k: v for k, v in snapshot(tmp_path / "tls").items() if k != "manifest.json"}
    local_files = {k: v for k, v in snapshot(tmp_path / "local").items() if k != "manifest.json"}
    assert tls_files == local_files
    assert not os.environ.get(ALLOW_LARGE_ENV)
    assert np.isfinite(read_rows(tmp_path / "tls")["range_m"]).all()
