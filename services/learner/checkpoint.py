"""Checkpoints without pickle: one safetensors file holding the online and target networks and
Adam's state as tensors, with the variant, counters, optimiser hyper-parameters and the run's
resolved config as JSON/TOML text in its metadata. Written to a temporary file and renamed, so a
crash never leaves a half-written checkpoint.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from services.learner.update import Learner

FORMAT = "tfdueling-checkpoint"
VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and what is wrong."""


@dataclass(frozen=True)
class CheckpointInfo:
    variant: str
    counters: dict[str, Any]
    config_toml: str


def save(path: Path, learner: Learner, counters: dict[str, Any], config_toml: str) -> None:
    """Write ``learner`` and ``counters`` to ``path`` atomically."""
    tensors = {f"online.{k}": v.contiguous() for k, v in learner.online.state_dict().items()}
    tensors |= {f"target.{k}": v.contiguous() for k, v in learner.target.state_dict().items()}
    optim = learner.optimizer.state_dict()
    for index, state in optim["state"].items():
        for key, value in state.items():
            tensor = value if isinstance(value, torch.Tensor) else torch.tensor(value)
            tensors[f"optim.{index}.{key}"] = tensor.contiguous()
    metadata = {
        "format": FORMAT,
        "version": str(VERSION),
        "variant": learner.cfg.variant,
        "counters": json.dumps({**counters, "updates": learner.updates}),
        "param_groups": json.dumps(optim["param_groups"]),
        "config": config_toml,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file({k: v.cpu() for k, v in tensors.items()}, str(tmp), metadata=metadata)
    os.replace(tmp, path)


def _open(path: Path) -> tuple[dict[str, str], dict[str, torch.Tensor]]:
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 - safe_open has no iter
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a readable checkpoint ({exc})") from exc
    if metadata.get("format") != FORMAT:
        raise CheckpointError(
            f"{path}: not a tfdueling checkpoint (format {metadata.get('format')!r})"
        )
    if metadata.get("version") != str(VERSION):
        raise CheckpointError(
            f"{path}: checkpoint version {metadata.get('version')!r}, this build reads {VERSION}"
        )
    return metadata, tensors


def read_info(path: Path) -> CheckpointInfo:
    """Variant, counters and config of a checkpoint, without building a network."""
    metadata, _ = _open(path)
    try:
        return CheckpointInfo(
            metadata["variant"], json.loads(metadata["counters"]), metadata["config"]
        )
    except (KeyError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path}: damaged metadata ({exc})") from exc


def _load_module(
    path: Path, prefix: str, module: torch.nn.Module, tensors: dict[str, torch.Tensor]
) -> None:
    expected = module.state_dict()
    given = {k.removeprefix(prefix): v for k, v in tensors.items() if k.startswith(prefix)}
    missing = sorted(set(expected) - set(given))
    unexpected = sorted(set(given) - set(expected))
    if missing or unexpected:
        raise CheckpointError(
            f"{path}: {prefix} tensors differ: missing {missing[:3]}, unexpected {unexpected[:3]}"
        )
    for key, value in given.items():
        if value.shape != expected[key].shape:
            shape, want = tuple(value.shape), tuple(expected[key].shape)
            raise CheckpointError(f"{path}: {prefix}{key} has shape {shape}, expected {want}")
    module.load_state_dict(given)


def load(path: Path, learner: Learner) -> dict[str, Any]:
    """Restore ``learner`` from ``path``; returns the saved counters."""
    metadata, tensors = _open(path)
    info = read_info(path)
    if info.variant != learner.cfg.variant:
        raise CheckpointError(
            f"{path}: checkpoint is variant {info.variant!r}, "
            f"the learner is {learner.cfg.variant!r}"
        )
    _load_module(path, "online.", learner.online, tensors)
    _load_module(path, "target.", learner.target, tensors)
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith("optim."):
            _, index, name = key.split(".", 2)
            state.setdefault(int(index), {})[name] = value
    groups = json.loads(metadata["param_groups"])
    for group in groups:
        if "betas" in group:
            group["betas"] = tuple(group["betas"])
    try:
        learner.optimizer.load_state_dict({"state": state, "param_groups": groups})
    except (ValueError, KeyError) as exc:
        raise CheckpointError(f"{path}: optimiser state does not fit this network ({exc})") from exc
    for group in learner.optimizer.param_groups:  # the configured rate wins over the saved one
        group["lr"] = learner.cfg.learning_rate
    learner.updates = int(info.counters.get("updates", 0))
    return info.counters


def load_network(path: Path, net: torch.nn.Module) -> CheckpointInfo:
    """Only the online network, e.g. for evaluation."""
    _, tensors = _open(path)
    info = read_info(path)
    variant = getattr(net, "variant", info.variant)
    if variant != info.variant:
        raise CheckpointError(
            f"{path}: checkpoint is variant {info.variant!r}, the network is {variant!r}"
        )
    _load_module(path, "online.", net, tensors)
    return info
