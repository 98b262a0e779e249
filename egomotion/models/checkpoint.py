"""Checkpoints: one safetensors file holding the weights, the optimizer state and a JSON header.

Layout of ``last.ckpt`` (a plain safetensors file, no pickle anywhere, so loading a checkpoint from an
untrusted source runs no code):

* tensors ``flow.<param>`` and ``disparity.<param>``: the two networks' ``state_dict``;
* tensors ``optimizer.<index>.<key>``: the optimizer's per-parameter state (Adam: ``step``,
  ``exp_avg``, ``exp_avg_sq``), ``index`` in the optimizer's parameter order;
* metadata key ``egomotion``: JSON ``{"format", "model_id", "network", "step", "epoch",
  "optimizer": {"param_groups", "scalars"}, "train": {...}}``, ``network`` the ``NetworkConfig``,
  ``train`` whatever the trainer records (its config, loss weights, data).

``model_id`` is the first 12 hex digits of the SHA-256 of the network config and weights, so the same
weights always have the same id whatever the optimizer state.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from ..files import write_atomically
from .networks import Networks, NetworkConfig

FORMAT = "egomotion-checkpoint/1"
_META_KEY = "egomotion"


class CheckpointError(ValueError):
    """A checkpoint file is missing, not a safetensors file, or not an egomotion checkpoint."""


@dataclass
class Checkpoint:
    """What :func:`load_checkpoint` returns."""

    networks: Networks
    model_id: str
    step: int = 0
    epoch: int = 0
    optimizer_state: dict | None = None  # ready for ``optimizer.load_state_dict`` (None: weights only)
    train: dict = field(default_factory=dict)
    path: Path | None = None


def _model_tensors(networks: Networks, dtype: torch.dtype | None = None) -> dict[str, torch.Tensor]:
    """The networks' state tensors by checkpoint name; floating-point ones cast to ``dtype`` where given."""
    tensors = {}
    for prefix, module in networks.modules().items():
        for name, value in module.state_dict().items():
            value = value.detach().to("cpu")
            if dtype is not None and value.is_floating_point():
                value = value.to(dtype)
            tensors[f"{prefix}.{name}"] = value.contiguous()
    return tensors


def compute_model_id(tensors: dict[str, torch.Tensor], config: NetworkConfig) -> str:
    """SHA-256 of the network config and the model tensors (sorted by name), 12 hex digits."""
    digest = hashlib.sha256(json.dumps(config.to_dict(), sort_keys=True).encode())
    for name in sorted(tensors):
        if not name.startswith(("flow.", "disparity.")):
            continue
        value = tensors[name].detach().to("cpu").contiguous()
        digest.update(name.encode())
        digest.update(str(value.dtype).encode())
        digest.update(value.view(torch.uint8).numpy().tobytes() if value.numel() else b"")
    return digest.hexdigest()[:12]


def model_id_of(networks: Networks) -> str:
    """The id of these weights (as a checkpoint of them would record)."""
    return compute_model_id(_model_tensors(networks), networks.config)


def _optimizer_tensors(state: dict) -> tuple[dict[str, torch.Tensor], dict]:
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict] = {}
    for index, values in state["state"].items():
        for key, value in values.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optimizer.{index}.{key}"] = value.detach().to("cpu").contiguous()
            else:
                scalars.setdefault(str(index), {})[key] = value
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def save_checkpoint(path: str | Path, networks: Networks, *, step: int = 0, epoch: int = 0,
                    optimizer: torch.optim.Optimizer | None = None, train: dict | None = None,
                    dtype: torch.dtype | None = None) -> str:
    """Write a checkpoint atomically (temporary file then rename); returns its ``model_id``.

    ``dtype`` (e.g. ``torch.float16``, for a shipped model half the size) stores the weights in that type; they
    load back into float32 networks, and the ``model_id`` is that of the stored weights."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = _model_tensors(networks, dtype)
    model_id = compute_model_id(tensors, networks.config)
    header = {"format": FORMAT, "model_id": model_id, "network": networks.config.to_dict(),
              "step": int(step), "epoch": int(epoch), "optimizer": None, "train": train or {}}
    if optimizer is not None:
        opt_tensors, header["optimizer"] = _optimizer_tensors(optimizer.state_dict())
        tensors.update(opt_tensors)
    def write(tmp: Path) -> None:
        save_file(tensors, str(tmp), metadata={_META_KEY: json.dumps(header)})
        os.chmod(tmp, 0o644)  # a plain data file (the temporary name is created private)

    write_atomically(path, write)
    return model_id


def read_header(path: str | Path) -> dict:
    """The JSON header of a checkpoint, without loading any tensor."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        with safe_open(str(path), framework="pt") as handle:
            meta = handle.metadata() or {}
    except Exception as exc:  # safetensors raises its own error types for corrupt files
        raise CheckpointError(f"{path}: not a safetensors checkpoint ({exc})") from None
    if _META_KEY not in meta:
        raise CheckpointError(f"{path}: a safetensors file but not an egomotion checkpoint (no '{_META_KEY}' header)")
    header = json.loads(meta[_META_KEY])
    if header.get("format") != FORMAT:
        raise CheckpointError(f"{path}: unsupported checkpoint format {header.get('format')!r} (expected {FORMAT})")
    return header


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu",
                    with_optimizer: bool = True) -> Checkpoint:
    """Load networks (and optimizer state) from a checkpoint; checks the weights against ``model_id``."""
    path = Path(path)
    header = read_header(path)
    config = NetworkConfig.from_dict(header["network"])
    networks = Networks.build(config)
    tensors: dict[str, torch.Tensor] = {}
    with safe_open(str(path), framework="pt", device="cpu") as handle:
        for key in handle.keys():
            if key.startswith(("flow.", "disparity.")) or (with_optimizer and key.startswith("optimizer.")):
                tensors[key] = handle.get_tensor(key)
    for prefix, module in networks.modules().items():
        state = {k[len(prefix) + 1:]: v for k, v in tensors.items() if k.startswith(prefix + ".")}
        missing, unexpected = module.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise CheckpointError(f"{path}: {prefix} network weights do not match its config "
                                  f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
    model_id = compute_model_id(tensors, config)
    if header.get("model_id") and header["model_id"] != model_id:
        raise CheckpointError(f"{path}: weights hash to {model_id}, header says {header['model_id']} (corrupt file?)")
    optimizer_state = None
    if with_optimizer and header.get("optimizer"):
        opt = header["optimizer"]
        state: dict[int, dict] = {}
        for key, value in tensors.items():
            if key.startswith("optimizer."):
                _, index, name = key.split(".", 2)
                state.setdefault(int(index), {})[name] = value.to(map_location)
        for index, values in opt.get("scalars", {}).items():
            state.setdefault(int(index), {}).update(values)
        optimizer_state = {"state": state, "param_groups": opt["param_groups"]}
    networks.to(map_location)
    return Checkpoint(networks, model_id, int(header.get("step", 0)), int(header.get("epoch", 0)),
                      optimizer_state, header.get("train", {}), path)
