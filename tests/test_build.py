"""`eatraj perception build`: a tiny two-phase curriculum on the example mesh target, end to end
(render, train from the previous phase, final model with target hash and seeds, eval), and its
phase-level resume."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from _tiny_data import dead_pid

from eatraj.cli import main
from perception.build import eta_seconds, merge, stage_weights
from perception.model_target import TARGET_FIELD
from perception.weights import read_info
from render.target import load_target

REPO = Path(__file__).resolve().parents[1]
WING = REPO / "data" / "target" / "single_wing"
PHASE = """
[[phases]]
name = "{name}"
render = "{repo}/data/configs/render_smoke.toml"
train = "{repo}/data/configs/train_keypoints.toml"
[phases.render_options]
root_seed = {seed}
samples_per_state = 6
[phases.train_options]
epochs = 1
batch_size = 8
holdout_fraction = 0.2
"""
TINY = (
    f'workers = 0\nselection_seeds = [7001]\n[scene]\ntarget = "{WING}/single_wing.obj"\n'
    f'target_keypoints = "{WING}/keypoints.json"\n'
    + PHASE.format(name="a", repo=REPO, seed=301)
    + PHASE.format(name="b", repo=REPO, seed=302)
    + """
[eval_options]
samples_per_state = 1
min_well_lit = 0
n_boot = 200
[eval_options.grid]
kind = "spherical"
range_m = [12.0]
azimuth_deg = [0.0, 180.0]
elevation_deg = [0.0]
"""
)


def test_merge_and_progress_weights() -> None:
    base = {"scene": {"sun": {"ambient": 0.08, "specular": 0.25}}, "root_seed": 1}
    merged = merge(base, {"scene": {"sun": {"ambient": 0.05}}, "root_seed": 2})
    assert merged == {"scene": {"sun": {"ambient": 0.05, "specular": 0.25}}, "root_seed": 2}
    assert base["scene"]["sun"]["ambient"] == 0.08
    stages = stage_weights([100, 200], [100, 200], [3, 1], 50)
    assert [s[0] for s in stages] == ["render", "train", "render", "train", "eval"]
    assert stages[1][2] == 4.0 * 300 and stages[-1][2] == 150.0
    assert eta_seconds(10.0, 25.0, 100.0) == pytest.approx(30.0)


@pytest.mark.slow
def test_build_end_to_end_and_resume(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "build.toml"
    config.write_text(TINY)
    out = tmp_path / "run"
    assert main(["perception", "build", "--config", str(config), "--out", str(out)]) == 0
    target = load_target(WING / "single_wing.obj", WING / "keypoints.json")
    info = read_info(out / "model.safetensors")
    assert info.keypoints == target.keypoint_names
    assert info.provenance[TARGET_FIELD] == target.sha256
    assert sorted(info.training_seeds) == [301, 302]
    assert info.selection_seeds == [7001]  # the build's selection_seeds, for eval to refuse
    refused = tmp_path / "refused"
    argv = ["perception", "eval", "--model", str(out / "model.safetensors"), "--seed", "7001"]
    assert main([*argv, "--out", str(refused)]) == 1
    assert "7001" in capsys.readouterr().err and not refused.exists()
    build = info.provenance["build"]
    assert [p["render_root_seed"] for p in build["phases"]] == [301, 302]
    assert build["eval_root_seeds"] and not set(build["eval_root_seeds"]) & {301, 302}
    phase_b = read_info(out / "phases" / "b" / "train" / "model.safetensors").provenance
    assert phase_b["init"] == str(out / "phases" / "a" / "train" / "model.safetensors")
    chosen = json.loads((out / "keypoints.json").read_text())
    assert [k["name"] for k in chosen["keypoints"]] == list(target.keypoint_names)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["target"]["sha256"] == target.sha256 and summary["eval"]["eval_set"]
    assert (out / "eval" / "summary.json").is_file()
    # Resume: both phases are done, so nothing is trained again and the model is kept.
    models = [out / "model.safetensors", *sorted((out / "phases").glob("*/train/model.*"))]
    stamps = [m.stat().st_mtime_ns for m in models]
    assert main(["perception", "build", "--config", str(config), "--out", str(out)]) == 0
    assert [m.stat().st_mtime_ns for m in models] == stamps
    timing = json.loads((out / "summary.json").read_text())["timing"]
    assert timing["runs"] == 2 and timing["complete"]
    first = summary["stage_seconds"]
    assert timing["stage_seconds_all_runs"]["phase a train"] >= first["phase a train"]
    assert timing["seconds_all_runs"] > summary["seconds_this_run"]
    assert "over 2 run(s)" in capsys.readouterr().out
    # Another build into the same directory is refused.
    config.write_text(TINY.replace("root_seed = 302", "root_seed = 303"))
    assert main(["perception", "build", "--config", str(config), "--out", str(out)]) == 1
    assert "holds another build" in capsys.readouterr().err
    # An eval seed that the build's settings were chosen on is refused before anything is written.
    config.write_text(TINY.replace("n_boot = 200", "n_boot = 200\nroot_seeds = [7001]"))
    fresh = tmp_path / "fresh"
    assert main(["perception", "build", "--config", str(config), "--out", str(fresh)]) == 1
    assert "eval root seed 7001 is also a selection seed" in capsys.readouterr().err
    assert not fresh.exists()


def test_phase_options_round_trip_through_toml_and_the_run_dir_is_checked(tmp_path: Path) -> None:
    import tomllib

    from eatraj.config import build, to_dict, to_toml
    from perception.curriculum import check_run_dir, check_seeds
    from perception.eval_protocol import EvalConfig
    from render.manifest import write_json
    from render.options import RenderConfig

    for cfg in (RenderConfig(root_seed=7, samples_per_state=3), EvalConfig(root_seeds=[5, 6])):
        assert build(type(cfg), tomllib.loads(to_toml(to_dict(cfg)))) == cfg
    check_run_dir(tmp_path / "new", "abc")  # nothing there yet
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="holds other files"):
        check_run_dir(tmp_path, "abc")
    with pytest.raises(ValueError, match="is not a directory"):
        check_run_dir(tmp_path / "notes.txt", "abc")
    run = tmp_path / "run"
    run.mkdir()
    write_json(run / "build.json", {"config_hash": "abc"})
    check_run_dir(run, "abc")
    with pytest.raises(ValueError, match="holds another build"):
        check_run_dir(run, "def")
    check_seeds([301, 302], [9101], [7001])
    with pytest.raises(ValueError, match="eval root seed 302"):
        check_seeds([301, 302], [302, 9101], [])
    with pytest.raises(ValueError, match="eval root seed 7001 is also a selection seed"):
        check_seeds([301, 302], [9101, 7001], [7001, 7002])


def test_a_killed_builds_json_temporaries_are_removed_and_nothing_else(tmp_path: Path) -> None:
    import os
    from types import SimpleNamespace

    from perception.curriculum import remove_dead_json_temporaries

    pid = dead_pid()
    phase = tmp_path / "phase-a"
    phase.mkdir()
    dead_top = tmp_path / f".tmp-build.json.{pid}"
    dead_phase = phase / f".tmp-done.json.{pid}"
    alive = phase / f".tmp-done.json.{os.getpid()}"
    user = tmp_path / f".tmp-notes.json.{pid}"
    for path in (dead_top, dead_phase, alive, user):
        path.write_text("{")
    link = tmp_path / f".tmp-keypoints.json.{pid + 1}"
    link.symlink_to(user)
    removed = remove_dead_json_temporaries(tmp_path, [SimpleNamespace(dir=phase)])
    assert sorted(removed) == sorted([dead_top, dead_phase])
    assert not dead_top.exists() and not dead_phase.exists()
    assert alive.exists() and user.exists() and link.is_symlink()


class _Interrupted:
    """Commands whose render takes a moment and whose training is interrupted (Ctrl-C)."""

    def render(self, cfg: object, out: Path) -> None:
        import time

        time.sleep(0.02)

    def train(self, cfg: object, out: Path) -> None:
        raise KeyboardInterrupt

    def evaluate(self, cfg: object, out: Path) -> None:
        raise AssertionError("not reached")


def test_the_timing_ledger_sums_interrupted_runs_and_distrusts_a_damaged_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from types import SimpleNamespace

    from perception.build_timing import NAME, BuildTiming
    from perception.curriculum import Curriculum, PhaseRun, run_curriculum

    phase = PhaseRun("a", tmp_path / "phases" / "a", None, SimpleNamespace(epochs=1), 10, "k")
    plan = Curriculum([phase], None, [], 0, [])
    for n_run in (1, 2):
        timing = BuildTiming.load(tmp_path)
        with pytest.raises(KeyboardInterrupt):
            run_curriculum(plan, tmp_path, None, _Interrupted(), timing)
        again = BuildTiming.load(tmp_path).summary()
        assert again["runs"] == n_run and again["complete"]
        assert set(again["stage_seconds_all_runs"]) == {"phase a render", "phase a train"}
        assert again["stage_seconds_all_runs"]["phase a render"] >= 0.02 * n_run
        assert again["seconds_all_runs"] >= 0.02 * n_run
    assert [r["status"] for r in BuildTiming.load(tmp_path).runs] == ["interrupted"] * 2
    # A run killed outright leaves "running": the totals become a lower bound.
    killed = BuildTiming.load(tmp_path)
    killed.begin_run()
    killed.save(tmp_path)
    later = BuildTiming.load(tmp_path)
    later.begin_run()
    assert not later.complete and later.summary()["runs"] == 4
    # One changed byte: the ledger is not trusted, and the build says so.
    path = tmp_path / NAME
    path.write_text(path.read_text().replace('"interrupted"', '"finished"', 1))
    capsys.readouterr()
    reset = BuildTiming.load(tmp_path)
    assert (
        reset.reset
        and not reset.runs
        and "unreadable (checksum mismatch)" in capsys.readouterr().err
    )
    reset.begin_run()
    assert not reset.complete
    # A link in the ledger's place is not followed.
    path.unlink()
    elsewhere = tmp_path / "elsewhere.json"
    killed.save(tmp_path)
    (tmp_path / NAME).rename(elsewhere)
    path.symlink_to(elsewhere)
    held = elsewhere.read_bytes()
    relinked = BuildTiming.load(tmp_path)
    assert relinked.reset and "not a regular file" in capsys.readouterr().err
    # Saving replaces the link by a file of its own; the file it pointed to is not touched.
    relinked.begin_run()
    relinked.save(tmp_path)
    assert not path.is_symlink() and path.is_file() and elsewhere.read_bytes() == held
    assert BuildTiming.load(tmp_path).runs == relinked.runs


def test_the_eta_of_a_resumed_build_uses_the_seconds_of_earlier_runs(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """A stage finished in an earlier run is skipped in no time now; the ETA still prices the
    work left at the rate the finished work took (100 s per 10 weight units)."""
    from perception.curriculum import Progress

    progress = Progress([("render", 0, 10.0), ("train", 0, 30.0)])
    eta = progress.step("phase a render", 10.0, 100.0)
    assert eta == pytest.approx(300.0)
    assert "1.7 min over all runs, ETA 5.0 min" in capsys.readouterr().err


def test_a_built_models_selection_seeds_join_those_it_inherited() -> None:
    from types import SimpleNamespace

    from perception.provenance import build_provenance

    last_phase = {"selection_root_seeds": [7004, 7001], "dataset_root_seeds": [301]}
    target = SimpleNamespace(sha256="ab", name="t")
    built = build_provenance(last_phase, target, [], [9101], [7002, 7001])
    assert built["selection_root_seeds"] == [7001, 7002, 7004]
    assert built["dataset_root_seeds"] == [301] and built["build"]["eval_root_seeds"] == [9101]
    assert last_phase["selection_root_seeds"] == [7004, 7001]  # the input is not modified
