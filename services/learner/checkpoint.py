"""Checkpoints without pickle: one safetensors file holding the online and target networks and
Adam's state as tensors, with the variant, counters, optimiser hyper-parameters, the run's
resolved config and the SHA-256 of the tensor bytes as JSON/TOML text in its metadata.

Durable and never half-written: :func:`save` writes a temporary file, fsyncs it and reads it
back to verify it, and only then moves the previous checkpoint aside (``previous``, when it
verifies), renames the new one into place and fsyncs the folder, so after a crash or a power
cut at any moment the folder holds the newest checkpoint or, between the two renames, the
previous one. A learner whose weights or optimiser state are not finite is never written: the
checkpoints there stay as they were. :func:`resume` restores the newest
file that verifies and says which it used and why it passed over the others.

Example::

    checkpoint.save(paths.checkpoint, learner, {"episodes": 12}, toml, paths.checkpoint_prev)
    resumed = checkpoint.resume([paths.checkpoint, paths.checkpoint_prev], learner)
    if resumed is not None:
        print(resumed.path, resumed.counters["episodes"], resumed.skipped)
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors

from common.config import Config, to_toml
from common.run_record import RunPaths
from services.learner.update import Learner

FORMAT = "tfdueling-checkpoint"
VERSION = 2  # 2: the metadata holds "sha256", the digest of the tensor bytes
READS = ("1", "2")  # a version-1 file has no digest and is read unchecked


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and what is wrong."""


@dataclass(frozen=True)
class CheckpointInfo:
    variant: str
    counters: dict[str, Any]
    config_toml: str


@dataclass(frozen=True)
class Resumed:
    """What :func:`resume` restored: the file, its counters, and why each newer file was not
    used (empty when the newest was)."""

    path: Path
    counters: dict[str, Any]
    skipped: tuple[str, ...]


def _tensors(learner: Learner) -> dict[str, torch.Tensor]:
    tensors = {f"online.{k}": v.contiguous() for k, v in learner.online.state_dict().items()}
    tensors |= {f"target.{k}": v.contiguous() for k, v in learner.target.state_dict().items()}
    for index, state in learner.optimizer.state_dict()["state"].items():
        for key, value in state.items():
            tensor = value if isinstance(value, torch.Tensor) else torch.tensor(value)
            tensors[f"optim.{index}.{key}"] = tensor.contiguous()
    return {k: v.cpu() for k, v in tensors.items()}


def _header(raw: bytes) -> tuple[dict[str, Any], int]:
    """The safetensors header (an 8-byte little-endian length, then JSON) and where the tensor
    bytes begin."""
    size = int.from_bytes(raw[:8], "little")
    if len(raw) < 8 or 8 + size > len(raw):
        raise ValueError(f"header of {size} bytes in a file of {len(raw)}")
    header = json.loads(raw[8 : 8 + size])
    if not isinstance(header, dict):
        raise ValueError("the header is not a JSON object")
    return header, 8 + size


def _encode(
    learner: Learner, tensors: dict[str, torch.Tensor], counters: dict[str, Any], config_toml: str
) -> bytes:
    """The bytes of a checkpoint of ``learner`` (its ``tensors``) and ``counters`` (``updates``
    is added)."""
    metadata = {
        "format": FORMAT,
        "version": str(VERSION),
        "variant": learner.cfg.variant,
        "counters": json.dumps({**counters, "updates": learner.updates}),
        "param_groups": json.dumps(learner.optimizer.state_dict()["param_groups"]),
        "config": config_toml,
    }
    unsigned = save_tensors(tensors, metadata=metadata)
    digest = hashlib.sha256(memoryview(unsigned)[_header(unsigned)[1] :]).hexdigest()
    return save_tensors(tensors, metadata={**metadata, "sha256": digest})


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save_run(paths: RunPaths, learner: Learner, counters: dict[str, Any], config: Config) -> None:
    """:func:`save` into a run's folder: its checkpoint, the previous one kept, with the run's
    configuration (the learner service and the local trainer both save this way)."""
    save(paths.checkpoint, learner, counters, to_toml(config), paths.checkpoint_prev)


def save(
    path: Path,
    learner: Learner,
    counters: dict[str, Any],
    config_toml: str,
    previous: Path | None = None,
) -> None:
    """Write ``learner`` and ``counters`` to ``path`` durably (see the module docstring); with
    ``previous``, the checkpoint ``path`` held is kept there if it verifies (a damaged one is
    replaced, so it never pushes out a good previous one).

    Raises:
        OSError: the file cannot be written (what the folder holds is still an earlier
            checkpoint).
        CheckpointError: a tensor of ``learner`` is not finite, or the file written does not
            read back (nothing is replaced).
    """
    tensors = _tensors(learner)
    damaged = [k for k, v in tensors.items() if v.is_floating_point() and not v.isfinite().all()]
    if damaged:
        raise CheckpointError(
            f"{path}: not written: {len(damaged)} tensors hold non-finite values (first "
            f"{damaged[0]}); the checkpoints there are kept"
        )
    data = _encode(learner, tensors, counters, config_toml)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        _verify(tmp)
    except (OSError, CheckpointError):
        tmp.unlink(missing_ok=True)
        raise
    if previous is not None and path.exists():
        try:
            _verify(path)
        except CheckpointError:
            pass  # not worth keeping
        else:
            os.replace(path, previous)
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _verify(path: Path) -> tuple[dict[str, str], bytes]:
    """The metadata and bytes of a checkpoint whose format, version and digest check out."""
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        raw = path.read_bytes()
        header, start = _header(raw)
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a readable checkpoint ({exc})") from exc
    metadata = header.get("__metadata__") or {}
    if metadata.get("format") != FORMAT:
        raise CheckpointError(
            f"{path}: not a tfdueling checkpoint (format {metadata.get('format')!r})"
        )
    if metadata.get("version") not in READS:
        raise CheckpointError(
            f"{path}: checkpoint version {metadata.get('version')!r}, this build reads {READS}"
        )
    if metadata["version"] != "1":
        digest = hashlib.sha256(memoryview(raw)[start:]).hexdigest()
        if metadata.get("sha256") != digest:
            raise CheckpointError(f"{path}: damaged (the tensor bytes fail their SHA-256)")
    return metadata, raw


def _open(path: Path) -> tuple[CheckpointInfo, dict[str, str], dict[str, torch.Tensor]]:
    metadata, raw = _verify(path)
    try:
        tensors = load_tensors(raw)
        info = CheckpointInfo(
            metadata["variant"], json.loads(metadata["counters"]), metadata["config"]
        )
    except (SafetensorError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{path}: not a readable checkpoint ({exc!r})") from exc
    return info, metadata, tensors


def read_info(path: Path) -> CheckpointInfo:
    """Variant, counters and config of a checkpoint, without building a network."""
    return _open(path)[0]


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
    """Restore ``learner`` from ``path``; returns the saved counters.

    Raises:
        CheckpointError: the file is missing, unreadable, damaged, or of another variant,
            network or optimiser.
    """
    info, metadata, tensors = _open(path)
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
    _like_params(learner.optimizer, state)
    groups = json.loads(metadata["param_groups"])
    for group in groups:
        if "betas" in group:
            group["betas"] = tuple(group["betas"])
    kernels = [(g.get("fused"), g.get("foreach")) for g in learner.optimizer.param_groups]
    for group, (fused, foreach) in zip(groups, kernels, strict=False):  # a mismatch: below
        # before the load: torch puts each moment's step count on the parameter's device only
        # for a group it reads as fused, which a GPU's fused Adam needs, whatever saved it
        group["fused"], group["foreach"] = fused, foreach
    try:
        learner.optimizer.load_state_dict({"state": state, "param_groups": groups})
    except (ValueError, KeyError) as exc:
        raise CheckpointError(f"{path}: optimiser state does not fit this network ({exc})") from exc
    for group, (fused, foreach) in zip(learner.optimizer.param_groups, kernels, strict=True):
        group["lr"] = learner.cfg.learning_rate  # the configured rate wins over the saved one
        group["fused"], group["foreach"] = fused, foreach  # and so does this build's Adam kernel
    learner.updates = int(info.counters.get("updates", 0))
    return info.counters


def _like_params(
    optimizer: torch.optim.Optimizer, state: dict[int, dict[str, torch.Tensor]]
) -> None:
    """Give each moment tensor its parameter's memory layout: they are saved contiguous, the
    parameters of a CPU network are channels_last, and fused Adam walks a parameter and its
    moments in memory order, so a moment in the other layout would be paired with the wrong
    values."""
    params = [p for group in optimizer.param_groups for p in group["params"]]
    for index, entries in state.items():
        if not 0 <= index < len(params):
            continue  # load_state_dict names the mismatch
        param = params[index]
        for name, value in entries.items():
            if value.shape == param.shape:
                entries[name] = torch.empty_like(param, dtype=value.dtype).copy_(value)


def resume(paths: Sequence[Path], learner: Learner) -> Resumed | None:
    """Restore ``learner`` from the first of ``paths`` (newest first) that exists and loads;
    None when none exists (a new run).

    Raises:
        CheckpointError: files exist but none can be used (the message says why for each);
            the learner is then in no defined state.
    """
    skipped: list[str] = []
    for path in paths:
        if not path.exists():
            continue
        try:
            return Resumed(path, load(path, learner), tuple(skipped))
        except CheckpointError as exc:
            skipped.append(str(exc))
    if skipped:
        raise CheckpointError("no usable checkpoint: " + "; ".join(skipped))
    return None


def load_network(path: Path, net: torch.nn.Module) -> CheckpointInfo:
    """Only the online network, e.g. for evaluation."""
    info, _, tensors = _open(path)
    variant = getattr(net, "variant", info.variant)
    if variant != info.variant:
        raise CheckpointError(
            f"{path}: checkpoint is variant {info.variant!r}, the network is {variant!r}"
        )
    _load_module(path, "online.", net, tensors)
    return info
