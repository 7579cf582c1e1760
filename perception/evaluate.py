"""Accuracy of the perception map on a measurement dataset, by lighting and by range.

From the rows of a measurement job (:mod:`perception.measure`), per group of samples:

- ``kp_median_px``, ``kp_p90_px``: median and 90th percentile of the pixel error of the visible
  keypoints (detected vs ground truth), over all samples of the group; each image is scored
  against the true labels or the target's symmetric twin labeling, whichever fits it better
  (:mod:`perception.symmetry`; the position is the same under both);
- ``acceptance``: fraction of samples whose pose passed the rejection rule (``ok``);
- ``rel_median``, ``rel_p90``: median and 90th percentile of ``||z|| / range`` over the accepted
  samples.

Groups: ``well_lit`` (Sun angle below ``lit_deg``, default 60 degrees), ``poorly_lit`` (above
``dark_deg``, default 120 degrees), ``all``, and range bins ``[edges[i], edges[i+1])``, each
also split into the two lighting groups.

The state dependence that the planner exploits is summarised by :func:`state_dependence`: the
ratios ``poorly_lit / well_lit`` and ``far / near`` (last / first range bin) of ``rel_median``,
``rel_p90`` and ``kp_median_px``, and the drop in acceptance between the same groups.

Uncertainty: with ``n_boot > 0`` each group also gets ``rel_median_ci`` and ``acceptance_ci``,
percentile intervals of a cluster bootstrap over *states* (:func:`bootstrap_interval`): samples
of one state share its range and lighting, so they are not independent, and resampling states
(with all their samples) is what a fresh grid of the same kind would vary. Pooled root seeds
render the same states again; their samples join the state's cluster. The two contrasts of
:func:`state_dependence` get ``rel_median_ratio_ci`` and ``acceptance_drop_ci`` from the same
bootstrap, both groups resampled together in each replicate (:func:`bootstrap_contrast`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import pandas as pd

from perception.dataset import keypoint_columns
from perception.symmetry import alternative_labels, better_labeling_errors
from render.target import load_target


def detected_keypoints(rows: pd.DataFrame, n_keypoints: int) -> np.ndarray:
    """Detected ``uv: [N, K, 2]`` from the columns ``det{k}_u, det{k}_v``."""
    return np.stack(
        [rows[[f"det{k}_u", f"det{k}_v"]].to_numpy(float) for k in range(n_keypoints)], axis=1
    )


def n_keypoints_of(rows: pd.DataFrame) -> int:
    """Number of keypoints ``K`` with detection columns in ``rows``."""
    k = 0
    while f"det{k}_u" in rows.columns:
        k += 1
    if k == 0:
        raise ValueError("rows hold no detected keypoints (not a measurement dataset)")
    return k


def keypoint_errors_of(
    rows: pd.DataFrame,
    camera_matrix: np.ndarray,
    image_size: tuple[int, int],
    body_points: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-keypoint pixel errors ``[N, K]`` and the visibility ``[N, K]`` they are taken over,
    each row scored against the better of the two labelings (module docstring); ``body_points:
    [K, 3]`` are the target's keypoints (default: the shipped target's)."""
    k = n_keypoints_of(rows)
    uv, visible = keypoint_columns(rows, k)
    uv_alt, visible_alt = alternative_labels(
        load_target().keypoints if body_points is None else body_points,
        rows[["target_qx", "target_qy", "target_qz", "target_qw"]].to_numpy(float),
        rows[["x0", "x1", "x2"]].to_numpy(float),
        camera_matrix,
        image_size,
        visible,
    )
    return better_labeling_errors(detected_keypoints(rows, k), (uv, visible), (uv_alt, visible_alt))


def _cluster_draws(
    clusters: np.ndarray, n_boot: int, level: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Cluster index of each value ``[N]`` and how often each of the ``C`` clusters is drawn in
    each replicate, ``[n_boot, C]`` (``C`` draws with replacement per replicate)."""
    if clusters.size == 0:
        raise ValueError("bootstrap: no values")
    if not 0 < level < 1:
        raise ValueError(f"bootstrap: level must be in (0, 1), got {level}")
    labels, idx = np.unique(clusters, return_inverse=True)
    c = len(labels)
    draws = np.random.default_rng(seed).multinomial(c, np.full(c, 1.0 / c), size=n_boot)
    return idx, draws


def _interval(replicates: np.ndarray, level: float) -> tuple[float, float]:
    """Percentile interval of the finite replicates (a replicate that drew no value of a group
    is NaN and left out)."""
    finite = replicates[np.isfinite(replicates)]
    if finite.size == 0:
        raise ValueError("bootstrap: no replicate drew a value of the group")
    lo, hi = np.quantile(finite, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def _replicate_medians(values: np.ndarray, idx: np.ndarray, draws: np.ndarray) -> np.ndarray:
    """Weighted median of ``values: [N]`` in each replicate, ``[n_boot]``: value ``i`` weighs
    ``draws[:, idx[i]]`` (``draws: [n_boot, C]``); NaN where a replicate gives no value weight.

    The mean of the lower and upper weighted medians (the first sorted value whose cumulative
    weight reaches half the total, and the first that passes it), so that with every cluster
    drawn once it is ``np.median(values)``, also for an even count."""
    if values.size == 0:
        return np.full(draws.shape[0], np.nan)
    order = np.argsort(values, kind="stable")
    cum = np.cumsum(draws[:, idx[order]].astype(float), axis=1)  # [n_boot, N]
    total = cum[:, -1]
    half = total[:, None] / 2.0
    v = values[order]
    medians = 0.5 * (v[np.argmax(cum >= half, axis=1)] + v[np.argmax(cum > half, axis=1)])
    return np.where(total > 0, medians, np.nan)


def _replicate_means(values: np.ndarray, idx: np.ndarray, draws: np.ndarray) -> np.ndarray:
    """Weighted mean of ``values: [N]`` in each replicate, ``[n_boot]`` (weights as in
    :func:`_replicate_medians`; NaN where a replicate gives no value weight)."""
    c = draws.shape[1]
    sums = draws @ np.bincount(idx, weights=values.astype(float), minlength=c)
    counts = draws @ np.bincount(idx, minlength=c).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1e-300), np.nan)


def bootstrap_interval(
    values: np.ndarray,
    clusters: np.ndarray,
    statistic: Literal["median", "mean"] = "median",
    n_boot: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile interval of the median (or mean) of ``values`` under a cluster bootstrap.

    Each replicate draws the clusters (states) with replacement, each drawn cluster bringing
    all its values; the replicate's statistic is the weighted median (the midpoint convention
    of ``np.median``) or mean of the values, weighted by how often their cluster was drawn.
    Vectorized: ``weights: [n_boot, N]``.

    Parameters
    ----------
    values : ``[N]`` finite values (e.g. ``||z|| / range`` of accepted samples).
    clusters : ``[N]`` cluster label of each value (e.g. ``state_index``).
    statistic : ``"median"``, or ``"mean"`` (e.g. the acceptance, with ``values`` the 0/1
        ``ok`` flags).
    n_boot : bootstrap replicates.
    level : coverage of the interval, in (0, 1).
    seed : seed of the replicates (the interval is deterministic for a seed).

    Returns
    -------
    (lo, hi) : the ``(1 - level) / 2`` and ``(1 + level) / 2`` quantiles of the replicates.
    """
    replicates = {"median": _replicate_medians, "mean": _replicate_means}[statistic]
    idx, draws = _cluster_draws(clusters, n_boot, level, seed)
    return _interval(replicates(values, idx, draws), level)


def bootstrap_contrast(
    rel: np.ndarray,
    ok: np.ndarray,
    clusters: np.ndarray,
    worse: np.ndarray,
    better: np.ndarray,
    n_boot: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> dict[str, list[float]]:
    """Intervals of the contrast of two groups under the cluster bootstrap of
    :func:`bootstrap_interval`: the clusters of both groups are drawn together in each replicate,
    which then gives the ratio ``median(worse) / median(better)`` of ``rel`` over accepted
    samples and the acceptance drop ``mean(ok | better) - mean(ok | worse)``.

    Parameters
    ----------
    rel : ``[N]`` relative errors (``||z|| / range``; only the accepted ones are used).
    ok : ``[N]`` accepted flags.
    clusters : ``[N]`` cluster (state) of each sample.
    worse, better : ``[N]`` bool masks of the two groups (e.g. poorly lit, well lit).
    n_boot, level, seed : as in :func:`bootstrap_interval`.

    Returns
    -------
    ``{"rel_median_ratio_ci": [lo, hi], "acceptance_drop_ci": [lo, hi]}``.
    """
    sel = worse | better
    idx, draws = _cluster_draws(clusters[sel], n_boot, level, seed)
    ok, rel, worse, better = ok[sel], rel[sel], worse[sel], better[sel]
    w, b = worse & ok, better & ok
    ratio = _replicate_medians(rel[w], idx[w], draws) / _replicate_medians(rel[b], idx[b], draws)
    drop = _replicate_means(ok[better], idx[better], draws) - _replicate_means(
        ok[worse], idx[worse], draws
    )
    return {
        "rel_median_ratio_ci": list(_interval(ratio, level)),
        "acceptance_drop_ci": list(_interval(drop, level)),
    }


@dataclass(frozen=True)
class Samples:
    """The per-sample arrays of a measurement table (``N`` rows) that the group metrics select
    from: keypoint errors ``err: [N, K]`` and the visibility ``visible: [N, K]`` they are taken
    over (:func:`keypoint_errors_of`), accepted flags ``ok: [N]``, relative errors ``rel: [N]``
    (``||z|| / range``) and the state of each sample ``states: [N]`` (the bootstrap's cluster)."""

    err: np.ndarray
    visible: np.ndarray
    ok: np.ndarray
    rel: np.ndarray
    states: np.ndarray


def group_metrics(
    samples: Samples, select: np.ndarray, n_boot: int = 0, level: float = 0.95
) -> dict[str, Any]:
    """The metrics of the module docstring for the samples where ``select`` (``[N]`` bool); with
    ``n_boot > 0`` also the state-bootstrap intervals ``rel_median_ci`` and ``acceptance_ci``."""
    n = int(select.sum())
    if n == 0:
        return {"n": 0}
    e = samples.err[select][samples.visible[select]]
    ok = samples.ok[select]
    rel = samples.rel[select][ok]
    out: dict[str, Any] = {
        "n": n,
        "kp_median_px": float(np.median(e)) if e.size else None,
        "kp_p90_px": float(np.quantile(e, 0.9)) if e.size else None,
        "acceptance": float(ok.mean()),
        "rel_median": float(np.median(rel)) if rel.size else None,
        "rel_p90": float(np.quantile(rel, 0.9)) if rel.size else None,
    }
    if n_boot > 0:
        states = samples.states[select]
        out["n_states"] = int(np.unique(states).size)
        out["acceptance_ci"] = list(bootstrap_interval(ok, states, "mean", n_boot, level))
        out["rel_median_ci"] = (
            list(bootstrap_interval(rel, states[ok], "median", n_boot, level)) if rel.size else None
        )
    return out


def summarize(
    rows: pd.DataFrame,
    range_edges: list[float],
    camera_matrix: np.ndarray,
    image_size: tuple[int, int],
    lit_deg: float = 60.0,
    dark_deg: float = 120.0,
    n_boot: int = 0,
    level: float = 0.95,
    body_points: np.ndarray | None = None,
) -> dict[str, Any]:
    """Metrics for the lighting groups and range bins (module docstring).

    Parameters
    ----------
    rows
        Measurement rows (with ground-truth keypoints, detections and PnP results).
    range_edges
        Increasing bin edges in metres.
    camera_matrix, image_size
        Intrinsics ``[3, 3]`` and ``(height, width)`` of the rendered images.
    lit_deg, dark_deg
        Sun-angle thresholds of the well-lit and poorly lit groups.
    n_boot, level
        State-bootstrap replicates and interval coverage (``n_boot = 0``: no intervals).
    body_points
        The target's keypoints ``[K, 3]`` (default: the shipped target's).
    """
    rng = rows["range_m"].to_numpy(float)
    samples = Samples(
        *keypoint_errors_of(rows, camera_matrix, image_size, body_points),
        ok=rows["ok"].to_numpy(bool),
        rel=rows["z_norm"].to_numpy(float) / rng,
        states=rows["state_index"].to_numpy(int),
    )
    sun = np.degrees(rows["sun_angle_rad"].to_numpy(float))
    lit, dark = sun < lit_deg, sun > dark_deg
    every = np.ones(len(rows), dtype=bool)

    def metrics(select: np.ndarray) -> dict[str, Any]:
        return group_metrics(samples, select, n_boot, level)

    out: dict[str, Any] = {
        "all": metrics(every),
        "well_lit": metrics(lit),
        "poorly_lit": metrics(dark),
        "by_range": [],
    }
    in_bin = []  # [N] bool mask of each range bin
    for lo, hi in zip(range_edges[:-1], range_edges[1:], strict=True):
        sel = (rng >= lo) & (rng < hi)
        in_bin.append(sel)
        out["by_range"].append(
            {
                "range_m": [lo, hi],
                "all": metrics(sel),
                "well_lit": metrics(sel & lit),
                "poorly_lit": metrics(sel & dark),
            }
        )
    reasons = rows.loc[~samples.ok, "reason"].value_counts()
    out["rejections"] = {str(r): int(c) for r, c in reasons.items()}
    out["state_dependence"] = state_dependence(out)
    if n_boot > 0:
        dep, ok = out["state_dependence"], samples.ok

        def contrast(worse: np.ndarray, better: np.ndarray) -> dict[str, list[float]]:
            if not (worse & ok).any() or not (better & ok).any():
                return {}
            return bootstrap_contrast(samples.rel, ok, samples.states, worse, better, n_boot, level)

        dep["poorly_vs_well_lit"].update(contrast(dark, lit))
        if "far_vs_near" in dep:
            dep["far_vs_near"].update(contrast(in_bin[-1], in_bin[0]))
    return out


def scene_metrics(
    rows: pd.DataFrame, range_edges: list[float], scene: Any, **options: Any
) -> dict[str, Any]:
    """:func:`summarize` with the camera and the target keypoints of ``scene``
    (:class:`render.scene.SceneConfig`); ``options``: ``lit_deg``, ``dark_deg``, ``n_boot``,
    ``level``."""
    cam = scene.camera
    body = scene.load_target().keypoints
    return summarize(rows, range_edges, cam.K, (cam.height, cam.width), body_points=body, **options)


def _contrast(worse: dict[str, Any], better: dict[str, Any]) -> dict[str, float | None]:
    """Ratios ``worse / better`` of the error metrics and the acceptance drop of two groups."""

    def ratio(key: str) -> float | None:
        a, b = worse.get(key), better.get(key)
        return float(a / b) if a is not None and b else None

    drop = (
        float(better["acceptance"] - worse["acceptance"])
        if "acceptance" in worse and "acceptance" in better
        else None
    )
    return {
        "rel_median_ratio": ratio("rel_median"),
        "rel_p90_ratio": ratio("rel_p90"),
        "kp_median_ratio": ratio("kp_median_px"),
        "acceptance_drop": drop,
    }


def state_dependence(metrics: dict[str, Any]) -> dict[str, Any]:
    """How much worse the sensor is when poorly lit and far away (module docstring).

    ``metrics`` is the output of :func:`summarize` (its ``well_lit``, ``poorly_lit`` and
    ``by_range`` entries); ratios are ``None`` where a group has no accepted sample.
    """
    bins = metrics["by_range"]
    out: dict[str, Any] = {
        "poorly_vs_well_lit": _contrast(metrics["poorly_lit"], metrics["well_lit"])
    }
    if len(bins) >= 2:
        out["far_vs_near"] = {
            "ranges_m": [bins[-1]["range_m"], bins[0]["range_m"]],
            **_contrast(bins[-1]["all"], bins[0]["all"]),
        }
    return out


def per_state(rows: pd.DataFrame) -> pd.DataFrame:
    """Per-state statistics: samples, acceptance rate and mean / max ``||z||`` of accepted ones."""
    ok = rows["ok"].to_numpy(bool)
    frame = pd.DataFrame(
        {
            "state_index": rows["state_index"],
            "ok": ok,
            "z_ok": np.where(ok, rows["z_norm"], np.nan),
            "range_m": rows["range_m"],
            "sun_angle_rad": rows["sun_angle_rad"],
        }
    )
    return frame.groupby("state_index").agg(
        n=("ok", "size"),
        acceptance=("ok", "mean"),
        z_mean=("z_ok", "mean"),
        z_max=("z_ok", "max"),
        range_m=("range_m", "first"),
        sun_angle_rad=("sun_angle_rad", "first"),
    )
