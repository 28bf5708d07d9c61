"""The resumable training state: one file that holds everything a run needs to go on.

``Trainer`` writes it every ``TrainConfig.checkpoint_every`` steps and at the end of a call;
the same command run again resumes from it (``skillmemo-policy train`` does so by default).
On one CPU process the resumed run's weights equal an uninterrupted run's bit for bit.

File layout (``torch.save`` of plain containers, read with ``weights_only=True``)::

    {
      "format": "skillmemo.train-state", "version": 1, "family": "egts-diffusion",
      "step": 1200,                          # optimiser steps done = the next step to run
      "model_config": {...}, "train_config": {...}, "data": "<16 hex>",   # what the run is
      "world_size": 1,                       # processes that wrote it (any world size resumes)
      "model": {...}, "ema": {...} | None,   # raw and EMA weights
      "optimizer": {...}, "heads": {...} | None, "syn_heads": {...} | None, "route_info": {...},
      "rng": {"numpy": {...}, "torch": ByteTensor, "torch_global": ByteTensor},
      "history": [...], "seconds": 812.4,
    }

The learning rate is a function of the step (no scheduler object to keep).  The write is atomic:
a temp file in the same folder, flushed and fsynced, renamed over the old one, and the folder
fsynced, so a kill at any moment leaves either the previous state or the new one, plus at
most a stray ``.tmp-PID`` file that the next write removes.

Resuming is refused with one line (:class:`TrainStateError`) when the file is truncated or
corrupt (never a silent restart from step 0), is not a training state (a policy checkpoint, say),
comes from another model family, or was made with another config or other demonstrations; the
line names the fields that differ.  Fields that say *how* a run computes, not *what* it
computes (:data:`RESUME_FREE`: device, threads, compile, precision, progress, checkpoint and
log cadence), may change between a run and its resume; so may ``steps`` when the learning
rate does not depend on it (``lr_schedule="constant"``), which is how a run is extended.
"""

from __future__ import annotations

import glob
import hashlib
import os
import pickle
import warnings
from pathlib import Path
from typing import Any

import torch

FORMAT = "skillmemo.train-state"
VERSION = 1
FAMILY = "egts-diffusion"  # the model family this trainer trains (policy_client.model.EGTSPolicy)
POLICY_FORMAT = "skillmemo.policy"  # checkpoint.FORMAT, named here to say what a wrong file is

# TrainConfig fields that may differ between a run and its resume
RESUME_FREE = frozenset({"progress", "num_threads", "device", "precision", "compile", "checkpoint_every", "log_every"})


class TrainStateError(ValueError):
    """A training state that cannot be resumed; the message is one line naming the file and why."""


def default_state_path(out: str | os.PathLike) -> Path:
    """Where ``skillmemo-policy train --out run/policy.pt`` keeps its state: ``run/policy.state.pt``."""
    p = Path(out)
    return p.with_name(p.stem + ".state.pt")


def data_fingerprint(dataset) -> str:
    """sha256 over the training windows' sources (observations, actions, tokens, task ids), 16 hex."""
    h = hashlib.sha256()
    for name in ("obs", "action"):
        a = getattr(dataset, name)
        h.update(name.encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    h.update(repr(sorted(dataset.task_tokens.items())).encode())
    h.update(str(len(dataset)).encode())
    return h.hexdigest()[:16]


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_state(path: str | os.PathLike, blob: dict[str, Any]) -> None:
    """Write ``blob`` to ``path`` atomically (temp file, fsync, rename, fsync of the folder)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for stray in glob.glob(glob.escape(str(path)) + ".tmp-*"):  # left by a run killed mid-write
        try:
            os.unlink(stray)
        except FileNotFoundError:
            pass
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save({"format": FORMAT, "version": VERSION, "family": FAMILY, **blob}, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def read_state(path: str | os.PathLike) -> dict[str, Any]:
    """The state in ``path``; :class:`TrainStateError` if it is not a whole training state of this family."""
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            blob = torch.load(os.fspath(path), map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, EOFError, RuntimeError, ValueError, OSError) as e:
        raise TrainStateError(f"{path}: truncated or corrupt training state ({type(e).__name__}); not resuming from it: "
                              "delete it, or pass --restart to train from step 0") from None
    if not isinstance(blob, dict):
        raise TrainStateError(f"{path}: not a {FORMAT} file")
    if blob.get("format") == POLICY_FORMAT:
        raise TrainStateError(f"{path}: a policy checkpoint ({POLICY_FORMAT}), not a training state; "
                              "training resumes from the .state.pt file beside it")
    if blob.get("format") != FORMAT:
        raise TrainStateError(f"{path}: not a {FORMAT} file (format {blob.get('format')!r})")
    if blob.get("version") != VERSION:
        raise TrainStateError(f"{path}: training-state version {blob.get('version')!r}, this code reads {VERSION}")
    if blob.get("family") != FAMILY:
        raise TrainStateError(f"{path}: a training state of model family {blob.get('family')!r}, this trainer trains {FAMILY!r}")
    need = {"step": int, "model_config": dict, "train_config": dict, "data": str, "model": dict, "optimizer": dict, "rng": dict}
    missing = [k for k, t in need.items() if not isinstance(blob.get(k), t)]
    if missing:
        raise TrainStateError(f"{path}: truncated or corrupt training state (no {', '.join(missing)}); not resuming from it")
    return blob


def config_differences(blob: dict[str, Any], model_cfg: dict, train_cfg: dict, data: str) -> list[str]:
    """``["TrainConfig.lr 0.001 -> 0.0001", ...]``: what the state was made with against this run."""
    out = []
    for cls, theirs, ours, free in (("ModelConfig", blob["model_config"], model_cfg, frozenset()),
                                    ("TrainConfig", blob["train_config"], train_cfg, RESUME_FREE)):
        skip = set(free)
        if cls == "TrainConfig" and ours.get("lr_schedule") == "constant" == theirs.get("lr_schedule"):
            skip.add("steps")  # the lr does not depend on it: the run may be extended
        for k in sorted(set(theirs) | set(ours)):
            if k in skip:
                continue
            a, b = theirs.get(k, "<unset>"), ours.get(k, "<unset>")
            if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
                a, b = list(a), list(b)
            if a != b:
                out.append(f"{cls}.{k} {a!r} -> {b!r}")
    if blob["data"] != data:
        out.append(f"demonstrations {blob['data']} -> {data}")
    return out


def check_resumable(path: str | os.PathLike, blob: dict[str, Any], model_cfg: dict, train_cfg: dict, data: str) -> None:
    """:class:`TrainStateError` naming the differing fields if ``blob`` was made by another run."""
    diff = config_differences(blob, model_cfg, train_cfg, data)
    if diff:
        raise TrainStateError(f"{path}: made with another config ({'; '.join(diff)}); rerun with the flags it was made "
                              "with, or pass --restart to train anew")
    if blob["step"] > train_cfg["steps"]:
        raise TrainStateError(f"{path}: already at step {blob['step']}, past TrainConfig.steps={train_cfg['steps']}")
