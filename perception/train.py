"""Training of the keypoint network: loss, held-out split, epochs, checkpoints and resume.

Loss per batch (DSNT, Nibali et al. 2018), per image averaged over its visible keypoints:

- coordinate term: Euclidean distance between decoded and true coordinates, in heatmap cells
  (``||uv_hat - uv|| / 4``);
- heatmap regulariser: Jensen-Shannon divergence between the normalised heatmap and a Gaussian
  of ``sigma = 1`` cell centred on the true keypoint (weight ``js_weight``);
- symmetry: the two terms are computed for the true labels and for the target's symmetric twin
  labeling (:mod:`perception.symmetry`) and each image keeps the smaller (the pose ``R`` and
  ``R S`` look alike from the lit side; the position is the same under both);
- confidence term: binary cross-entropy of the confidence logit against "visible and currently
  localised within ``conf_tol_px``" (the coordinate error is detached), over all keypoints
  (weight ``conf_weight``), so the confidence says which keypoints PnP can trust, including
  visible ones too dark to localise.

Determinism: the held-out split, the batch order and the augmentations of epoch ``e`` come from
generators seeded by ``SeedSequence([seed, e])``; with ``torch.use_deterministic_algorithms`` and
a fixed thread count, a run (and a resumed run) gives the same weights for the same seed.

Init (``config.init``): the weights of a model of the same keypoints, of a model of another
target with as many keypoints (its heatmaps then learn the new target's keypoints, in order), or
of a model whose keypoints are some of the dataset's (its heads copied by keypoint name, the new
keypoints' rows freshly initialized: :mod:`perception.head_transfer`).

Device: the CPU, or the GPU when torch finds one (:func:`training_device`); checkpoints and the
returned network are on the CPU either way.

Checkpoints: after every epoch ``checkpoint.safetensors`` (network, Adam moments, epoch, history,
config hash) is written atomically in the output directory with the SHA-256 of its content
(:func:`checkpoint_sha256`, in its metadata); running again with the same configuration resumes
after the last complete epoch, a different configuration is refused, and a checkpoint whose
content does not match its checksum (or that is truncated) is refused and left in place. One
without a checksum (written before checkpoints carried one) is resumed from with a warning, its
structure, shapes and configuration still checked: refused, it would make every earlier run,
and every finished phase of an earlier build, train again from scratch.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from torch import Tensor
from torch.nn import functional as F
from tqdm import tqdm

from perception.augment import augment_batch
from perception.dataset import KeypointData
from perception.head_transfer import transfer_weights
from perception.model_target import model_target_sha256
from perception.network import ARCHITECTURE, KeypointNet, pixels_to_cells
from perception.options import TrainConfig
from perception.symmetry import better_labeling_errors
from perception.weights import load_weights

log = logging.getLogger(__name__)

CHECKPOINT = "checkpoint.safetensors"
CHECKSUM = "sha256"
"""The checkpoint metadata key of :func:`checkpoint_sha256`."""


def _generator(seed: int, *stream: int) -> torch.Generator:
    state = np.random.SeedSequence([seed, *stream]).generate_state(2, dtype=np.uint32)
    return torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))


def split_indices(data: KeypointData, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Held-out split by state: ``(train_rows, holdout_rows)``; every sample of a state stays on
    one side, so the held-out error is measured on states the network never saw."""
    states = np.unique(data.state_index)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xC0FFEE]))
    n_hold = max(1, int(round(fraction * states.size)))
    held = rng.permutation(states)[:n_hold]
    mask = np.isin(data.state_index, held)
    if mask.all() or not mask.any():
        raise ValueError("dataset too small for a held-out split (need at least 2 states)")
    return np.flatnonzero(~mask), np.flatnonzero(mask)


def _gaussian_targets(uv_cells: Tensor, h: int, w: int, sigma: float = 1.0) -> Tensor:
    """Normalised Gaussian heatmaps ``[B, K, h, w]`` centred at ``uv_cells [B, K, 2]``."""
    cols = torch.arange(w, dtype=uv_cells.dtype)
    rows = torch.arange(h, dtype=uv_cells.dtype)
    gu = torch.exp(-((cols - uv_cells[..., :1]) ** 2) / (2 * sigma**2))  # [B, K, w]
    gv = torch.exp(-((rows - uv_cells[..., 1:]) ** 2) / (2 * sigma**2))  # [B, K, h]
    g = gv[..., :, None] * gu[..., None, :]
    return g / g.sum(dim=(-2, -1), keepdim=True).clamp_min(1e-12)


def _js_divergence(p: Tensor, q: Tensor) -> Tensor:
    """Jensen-Shannon divergence of heatmaps ``[B, K, h, w]`` -> ``[B, K]``."""
    m = 0.5 * (p + q)

    def kl(a: Tensor, b: Tensor) -> Tensor:
        return (a * (torch.log(a.clamp_min(1e-12)) - torch.log(b.clamp_min(1e-12)))).sum((-2, -1))

    return 0.5 * kl(p, m) + 0.5 * kl(q, m)


def _hypothesis_loss(
    out: dict[str, Tensor], uv: Tensor, visible: Tensor, config: TrainConfig
) -> tuple[Tensor, Tensor]:
    """Per-image coordinate + heatmap loss ``[B]`` for one labeling, and the errors ``[B, K]``."""
    vis = visible.float()
    err_px = torch.linalg.norm(out["uv"] - uv, dim=-1)  # [B, K]
    h, w = out["prob"].shape[-2:]
    js = _js_divergence(out["prob"], _gaussian_targets(pixels_to_cells(uv), h, w))
    per_image = ((err_px / 4.0 + config.js_weight * js) * vis).sum(1) / vis.sum(1).clamp_min(1.0)
    return per_image, err_px


def keypoint_loss(
    out: dict[str, Tensor],
    uv: Tensor,
    visible: Tensor,
    config: TrainConfig,
    uv_alt: Tensor | None = None,
    visible_alt: Tensor | None = None,
) -> tuple[Tensor, dict[str, float]]:
    """The training loss (module docstring) and its parts.

    ``uv [B, K, 2]`` px and ``visible [B, K]`` are the labels; ``uv_alt, visible_alt`` the
    symmetric twin labeling (:mod:`perception.symmetry`): each image is scored against the
    labeling that fits it better.
    """
    loss_a, err_a = _hypothesis_loss(out, uv, visible, config)
    if uv_alt is None:
        per_image, err, vis = loss_a, err_a, visible
    else:
        loss_b, err_b = _hypothesis_loss(out, uv_alt, visible_alt, config)
        use_b = (loss_b < loss_a).detach()
        per_image = torch.where(use_b, loss_b, loss_a)
        err = torch.where(use_b[:, None], err_b, err_a)
        vis = torch.where(use_b[:, None], visible_alt, visible)
    has_vis = vis.any(dim=1).float()
    keypoints = (per_image * has_vis).sum() / has_vis.sum().clamp_min(1.0)
    conf_target = (vis & (err.detach() < config.conf_tol_px)).float()
    conf = F.binary_cross_entropy_with_logits(out["confidence_logit"], conf_target)
    loss = keypoints + config.conf_weight * conf
    return loss, {"keypoints": keypoints.item(), "conf": conf.item()}


def to_input(images: np.ndarray) -> Tensor:
    """uint8 images ``[B, H, W, 3]`` -> float network input ``[B, 3, H, W]`` in 0..1."""
    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0


@torch.inference_mode()
def predict(
    net: torch.nn.Module, images: np.ndarray, batch_size: int = 256
) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints and confidences for uint8 images ``[N, H, W, 3]``.

    Returns
    -------
    uv
        ``[N, K, 2]`` pixel coordinates.
    confidence
        ``[N, K]`` in 0..1.
    """
    uvs, confs = [], []
    device = next(net.parameters()).device
    for start in range(0, len(images), batch_size):
        x = to_input(images[start : start + batch_size]).to(device)
        out = net(x.contiguous(memory_format=torch.channels_last))
        uvs.append(out["uv"].float().cpu().numpy())
        confs.append(torch.sigmoid(out["confidence_logit"]).cpu().numpy())
    k = getattr(net, "n_keypoints", 0)
    if not uvs:
        return np.zeros((0, k, 2)), np.zeros((0, k))
    return np.concatenate(uvs), np.concatenate(confs)


def checkpoint_sha256(tensors: dict[str, Tensor], meta: dict[str, str]) -> str:
    """SHA-256 of a checkpoint's content: its metadata ``meta`` (sorted-key JSON) and then, by
    sorted name, each tensor's name, dtype and shape (JSON) and its raw bytes."""
    digest = hashlib.sha256(json.dumps(meta, sort_keys=True).encode())
    for name in sorted(tensors):
        tensor = tensors[name].detach().cpu().contiguous()
        digest.update(json.dumps([name, str(tensor.dtype), list(tensor.shape)]).encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy())
    return digest.hexdigest()


def _save_checkpoint(
    path: Path,
    net: KeypointNet,
    opt: torch.optim.Adam,
    epoch: int,
    history: list[dict[str, Any]],
    config_digest: str,
) -> None:
    tensors = {f"net.{k}": v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    steps = {}
    for i, p in enumerate(p for g in opt.param_groups for p in g["params"]):
        state = opt.state.get(p)
        if state:
            tensors[f"opt.{i}.exp_avg"] = state["exp_avg"].cpu().contiguous()
            tensors[f"opt.{i}.exp_avg_sq"] = state["exp_avg_sq"].cpu().contiguous()
            steps[i] = float(state["step"])
    meta = {
        "epoch": str(epoch),
        "history": json.dumps(history),
        "config_hash": config_digest,
        "steps": json.dumps(steps),
        "architecture": ARCHITECTURE,
    }
    meta[CHECKSUM] = checkpoint_sha256(tensors, meta)
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=meta)
    tmp.replace(path)


def _load_checkpoint(
    path: Path, net: KeypointNet, opt: torch.optim.Adam, config_digest: str
) -> tuple[int, list[dict[str, Any]]]:
    """Restore ``net`` and ``opt`` from a checkpoint; returns ``(epoch, history)``.

    A checkpoint without a checksum (written before checkpoints carried one) is used with a
    warning (module docstring).

    Raises
    ------
    ValueError
        The checkpoint belongs to another configuration, or it is truncated, damaged or does
        not match its checksum (one line naming it; the run directory is left as it is).
    """
    damaged = ValueError(
        f"checkpoint {path} is damaged or truncated; remove it to restart the training "
        "from scratch, or use another --out"
    )
    try:
        with safe_open(str(path), framework="pt") as fh:
            meta = fh.metadata() or {}
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    except (SafetensorError, OSError) as exc:
        raise damaged from exc
    recorded = meta.pop(CHECKSUM, None)
    if recorded is not None and recorded != checkpoint_sha256(tensors, meta):
        raise damaged
    if meta.get("config_hash") != config_digest:
        raise ValueError(
            f"{path.parent} holds a training run with a different configuration or dataset; "
            "use another --out directory"
        )
    if recorded is None:
        log.warning(
            "checkpoint %s carries no checksum (written before checkpoints carried one); "
            "resuming from it unverified",
            path,
        )
    try:
        net.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("net.")})
        steps = {int(k): float(v) for k, v in json.loads(meta["steps"]).items()}
        state = {}
        for i, p in enumerate(p for g in opt.param_groups for p in g["params"]):
            if i in steps:
                exp_avg, exp_avg_sq = tensors[f"opt.{i}.exp_avg"], tensors[f"opt.{i}.exp_avg_sq"]
                if exp_avg.shape != p.shape or exp_avg_sq.shape != p.shape:
                    raise damaged
                state[p] = {
                    "step": torch.tensor(steps[i]),
                    "exp_avg": exp_avg.to(p.device),
                    "exp_avg_sq": exp_avg_sq.to(p.device),
                }
        epoch, history = int(meta["epoch"]), json.loads(meta["history"])
    except (KeyError, RuntimeError, TypeError, ValueError) as exc:
        raise damaged from exc
    if not isinstance(history, list) or not 0 <= epoch <= len(history):
        raise damaged
    opt.state.update(state)
    return epoch, history


def training_device() -> torch.device:
    """The GPU when torch finds one (CUDA), else the CPU (the default on this project's machines).

    On a GPU cuBLAS is made deterministic (``CUBLAS_WORKSPACE_CONFIG``) and the few kernels
    without a deterministic version warn instead of failing; results then differ from the CPU's
    in the last bits (a seed reproduces on the same device)."""
    if not torch.cuda.is_available():
        return torch.device("cpu")
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    return torch.device("cuda")


def _lr_at(config: TrainConfig, epoch: int) -> float:
    """Cosine decay over the epochs (closed form, so resume needs only the epoch)."""
    return config.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * epoch / config.epochs)))


@torch.inference_mode()
def holdout_metrics(net: KeypointNet, data: KeypointData, rows: np.ndarray) -> dict[str, float]:
    """Median and 90th-percentile pixel error of the visible keypoints on ``rows``."""
    net.eval()
    uv_hat, _ = predict(net, data.images[rows])
    err, visible = better_labeling_errors(
        uv_hat, (data.uv[rows], data.visible[rows]), (data.uv_alt[rows], data.visible_alt[rows])
    )
    err = err[visible]
    return {"median_px": float(np.median(err)), "p90_px": float(np.quantile(err, 0.9))}


def train(
    data: KeypointData, out: Path, config: TrainConfig, config_digest: str
) -> tuple[KeypointNet, list[dict[str, Any]]]:
    """Train (or resume training) a keypoint network on ``data``; checkpoints go to ``out``.

    Parameters
    ----------
    data
        The training dataset (all rows; the held-out split is taken here).
    out
        Run directory for ``checkpoint.safetensors``.
    config
        Training options.
    config_digest
        Hash of the configuration and dataset; a checkpoint with another hash is refused.

    Returns
    -------
    net, history
        The trained network (eval mode) and one record per epoch (losses, held-out errors).
    """
    device = training_device()
    torch.set_num_threads(config.threads)
    torch.use_deterministic_algorithms(True, warn_only=device.type != "cpu")
    torch.manual_seed(config.seed)
    train_rows, hold_rows = split_indices(data, config.holdout_fraction, config.seed)
    if train_rows.size < config.batch_size:
        raise ValueError(
            f"{train_rows.size} training samples (after holding out {hold_rows.size}) are fewer "
            f"than batch_size {config.batch_size}: no training step would run; lower batch_size "
            "or render more samples"
        )
    net = KeypointNet(len(data.keypoint_names)).to(device, memory_format=torch.channels_last)
    opt = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    out = Path(out)
    ckpt = out / CHECKPOINT
    start, history = 0, []
    if ckpt.exists():
        start, history = _load_checkpoint(ckpt, net, opt, config_digest)
        log.info("resuming after epoch %d from %s", start, ckpt)
    elif config.init is not None:
        init_net, info = load_weights(config.init)
        init_names, names = tuple(info.keypoints), tuple(data.keypoint_names)
        other_target = model_target_sha256(info) != data.target_sha256
        if len(init_names) < len(names) and set(init_names) <= set(names):
            transfer_weights(init_net, init_names, net.cpu(), names)
            net.to(device, memory_format=torch.channels_last)
        elif init_names == names or (other_target and len(init_names) == len(names)):
            net.load_state_dict(init_net.state_dict())
        else:
            raise ValueError(f"init model {config.init} has other keypoints than the dataset")
        log.info("starting from the weights of %s", config.init)
    out.mkdir(parents=True, exist_ok=True)  # after every input check: a refused run writes nothing
    k = len(data.keypoint_names)
    # Both labelings travel through the augmentation together: [N, 2K, ...].
    uv_all = torch.from_numpy(np.concatenate([data.uv, data.uv_alt], axis=1).astype(np.float32))
    vis_all = torch.from_numpy(np.concatenate([data.visible, data.visible_alt], axis=1))
    for epoch in range(start, config.epochs):
        net.train()
        for group in opt.param_groups:
            group["lr"] = _lr_at(config, epoch)
        gen = _generator(config.seed, epoch + 1)
        order = train_rows[torch.randperm(train_rows.size, generator=gen).numpy()]
        n_batches = order.size // config.batch_size
        if config.max_steps_per_epoch:
            n_batches = min(n_batches, config.max_steps_per_epoch)
        losses = []
        bar = tqdm(
            range(n_batches),
            desc=f"epoch {epoch + 1}/{config.epochs}",
            disable=not sys.stderr.isatty(),
            leave=False,
        )
        for b in bar:
            rows = np.sort(order[b * config.batch_size : (b + 1) * config.batch_size])
            x, uv, vis = augment_batch(
                to_input(data.images[rows]), uv_all[rows], vis_all[rows], config.augment, gen
            )
            x, uv, vis = x.to(device), uv.to(device), vis.to(device)
            out_b = net(x.contiguous(memory_format=torch.channels_last))
            loss, parts = keypoint_loss(out_b, uv[:, :k], vis[:, :k], config, uv[:, k:], vis[:, k:])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(loss.item())
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}", kp=f"{parts['keypoints']:.3f}")
        record = {
            "epoch": epoch + 1,
            "lr": _lr_at(config, epoch),
            "train_loss": float(np.mean(losses)) if losses else float("nan"),
            "first_loss": losses[0] if losses else float("nan"),
            "last_loss": losses[-1] if losses else float("nan"),
            **{f"holdout_{k}": v for k, v in holdout_metrics(net, data, hold_rows).items()},
        }
        history.append(record)
        log.info(
            "epoch %d/%d: loss %.4f, held-out keypoint error median %.2f px, p90 %.2f px",
            epoch + 1,
            config.epochs,
            record["train_loss"],
            record["holdout_median_px"],
            record["holdout_p90_px"],
        )
        _save_checkpoint(ckpt, net, opt, epoch + 1, history, config_digest)
    net.eval()
    return net.cpu(), history


def training_summary(
    config: dict[str, Any],
    version: str,
    net: KeypointNet,
    data: KeypointData,
    history: list[dict[str, Any]],
    provenance: dict[str, Any],
    seconds: float,
) -> dict[str, Any]:
    """``summary.json`` of a training run: the options (``config``, a JSON-ready dictionary),
    the network's size, the dataset (as ``provenance`` records it), every epoch's ``history``
    with the last held-out keypoint errors, and the ``seconds`` of this run."""
    return {
        "version": version,
        "config": config,
        "architecture": ARCHITECTURE,
        "parameters": sum(p.numel() for p in net.parameters()),
        "dataset": provenance["dataset"],
        "dataset_manifest_hash": data.manifest_hash,
        "dataset_rows": len(data.images),
        "epochs": len(history),
        "holdout_median_px": history[-1]["holdout_median_px"],
        "holdout_p90_px": history[-1]["holdout_p90_px"],
        "history": history,
        "seconds_this_run": seconds,
    }
