"""Which torch device a learner computes on, and moving what it keeps back to the CPU.

The learners (``agents.learner``, ``critic.learner``) keep their networks, optimiser state and
update tensors on one device; everything that leaves them (bus messages, metrics, checkpoints)
is CPU numpy or CPU tensors, so a run trained on a GPU evaluates or resumes on a CPU-only machine.
"""

from __future__ import annotations

from typing import Any

import torch

from common.device_names import DEVICE_NAMES, DeviceName

__all__ = ["CPU", "DEVICE_NAMES", "DeviceName", "DeviceUnavailable", "resolve_device", "to_cpu"]

CPU = torch.device("cpu")


class DeviceUnavailable(ValueError):
    """The device asked for is not on this machine; the message names the flag that asked for it."""


def resolve_device(name: str, flag: str = "--device") -> torch.device:
    """The torch device for ``name`` (cpu, cuda, auto), or ``DeviceUnavailable`` naming ``flag``."""
    if name not in DEVICE_NAMES:
        raise DeviceUnavailable(f"{flag} {name!r}: must be one of {', '.join(DEVICE_NAMES)}")
    if name == "cpu":
        return CPU
    if torch.cuda.is_available():
        return torch.device("cuda")
    if name == "auto":
        return CPU
    built = "a CPU-only build" if torch.version.cuda is None else f"built for CUDA {torch.version.cuda}"
    raise DeviceUnavailable(f"{flag} cuda: no CUDA device is available here (torch {torch.__version__}, {built}); "
                            f"use {flag} cpu, or {flag} auto to take a GPU only where there is one")


def to_cpu(tree: Any) -> Any:
    """``tree`` (nested dicts / lists / tuples, e.g. a ``state_dict``) with every tensor moved to the CPU."""
    if isinstance(tree, torch.Tensor):
        return tree.detach().cpu()
    if isinstance(tree, dict):
        return type(tree)((k, to_cpu(v)) for k, v in tree.items())
    if isinstance(tree, list | tuple):
        return type(tree)(to_cpu(v) for v in tree)
    return tree
