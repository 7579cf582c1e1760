"""Tests of the shared pieces: config resolution, run directories, model Jacobians, CW, envelope file."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from eatraj.cli import main
from eatraj.config import ConfigError, config_hash, resolve
from envelope.envelope_file import QuadraticEnvelope, envelope_from_dict, load_envelope
from planner.cw import ClohessyWiltshire
from planner.model import Model, fd_jacobian
from render.outputs import RunWriter


@dataclass(frozen=True)
class _Inner:
    k: int = 1


@dataclass(frozen=True)
class _Schema:
    gamma: list[float] = field(default_factory=lambda: [0.0, 5.0])
    rollouts: int = 10
    name: str = "a"
    inner: _Inner = field(default_factory=_Inner)

    def __post_init__(self) -> None:
        if any(g < 0 for g in self.gamma):
            raise ValueError("gamma must be non-negative")


def test_config_layers_and_errors(tmp_path: Path) -> None:
    cfg_file = tmp_path / "c.toml"
    cfg_file.write_text('rollouts = 20\nname = "b"\n[inner]\nk = 3\n')
    cfg = resolve(_Schema, cfg_file, {"rollouts": 30, "name": None})
    assert (cfg.rollouts, cfg.name, cfg.inner.k, cfg.gamma) == (30, "b", 3, [0.0, 5.0])
    assert config_hash(cfg) == config_hash(resolve(_Schema, cfg_file, {"rollouts": 30}))
    assert config_hash(cfg) != config_hash(resolve(_Schema, cfg_file))
    bad = {
        "unknown = 1\n": "unknown config key 'unknown'",
        'rollouts = "x"\n': "rollouts: expected an integer",
        "gamma = [1.0, nan]\n": "gamma[1]: must be finite",
        "gamma = [-1.0]\n": "gamma must be non-negative",
        "[inner]\nq = 1\n": "unknown config key 'inner.q'",
    }
    for text, message in bad.items():
        cfg_file.write_text(text)
        with pytest.raises(ConfigError, match=message.replace("[", r"\[")):
            resolve(_Schema, cfg_file)


def test_run_writer_is_all_or_nothing(tmp_path: Path) -> None:
    out = tmp_path / "run"
    with RunWriter(out) as run:
        run.write_json("summary.json", {"x": np.float64(1.5), "y": float("nan")})
    assert json.loads((out / "summary.json").read_text()) == {"x": 1.5, "y": None}
    with pytest.raises(RuntimeError), RunWriter(out) as run:
        run.write_json("summary.json", {"x": 2})
        run.write_text("other.txt", "partial")
        raise RuntimeError("boom")
    assert json.loads((out / "summary.json").read_text())["x"] == 1.5
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]


class _Pendulum(Model):
    n, m, p, dt = 2, 1, 1, 0.1

    def f(self, X, U):
        th, om = X[..., 0], X[..., 1]
        return np.stack([th + self.dt * om, om - self.dt * np.sin(th) + self.dt * U[..., 0]], -1)

    def h(self, X):
        return X[..., :1]


def test_fd_jacobian_matches_analytic() -> None:
    rng = np.random.default_rng(0)
    X = rng.normal(size=(5, 2))
    U = rng.normal(size=(5, 1))
    A, B = _Pendulum().jac_f(X, U)
    A_exact = np.zeros((5, 2, 2))
    A_exact[:, 0, 0] = 1
    A_exact[:, 0, 1] = 0.1
    A_exact[:, 1, 0] = -0.1 * np.cos(X[:, 0])
    A_exact[:, 1, 1] = 1
    np.testing.assert_allclose(A, A_exact, atol=1e-8)
    np.testing.assert_allclose(B[:, 1, 0], 0.1, atol=1e-8)
    J = fd_jacobian(lambda Z: Z**2, np.array([1.0, -2.0]))
    np.testing.assert_allclose(J, np.diag([2.0, -4.0]), atol=1e-7)


def test_cw_zoh_matches_fine_integration() -> None:
    model = ClohessyWiltshire(dt=10.0)
    fine = ClohessyWiltshire(dt=0.01)
    x0 = np.array([7.0, 20.0, 10.0, 0.01, -0.02, 0.005])
    u = np.array([1e-3, -2e-3, 5e-4])
    x_coarse = model.f(x0, u)
    x_fine = fine.rollout(x0, np.tile(u, (1000, 1)))[-1]
    np.testing.assert_allclose(x_coarse, x_fine, rtol=1e-9, atol=1e-9)
    A, B = model.jac_f(x0[None], u[None])
    assert A.shape == (1, 6, 6) and B.shape == (1, 6, 3)
    with pytest.raises(ValueError, match="time step"):
        ClohessyWiltshire(dt=-1.0)


def test_envelope_file_validation(tmp_path: Path) -> None:
    env = QuadraticEnvelope(Q=np.eye(6) * 0.01, b=np.zeros(6), c=0.1, estimator="max")
    path = tmp_path / "env.json"
    path.write_text(json.dumps(env.to_dict()))
    loaded = load_envelope(path, state_dim=6)
    np.testing.assert_allclose(loaded(np.ones((2, 6))), [0.16, 0.16])
    good = env.to_dict()
    cases = {
        "not positive semidefinite": {"Q": (-np.eye(6)).tolist()},
        "state_dim": {"state_dim": 3},
        "finite": {"c": float("nan")},
        "kind": {"kind": "cubic"},
    }
    for message, change in cases.items():
        with pytest.raises(ValueError, match=message):
            envelope_from_dict({**good, **change}, state_dim=6)
    with pytest.raises(ValueError, match="not found"):
        load_envelope(tmp_path / "missing.json")


def test_cli_help_lists_commands(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    assert "eatraj" in capsys.readouterr().out
