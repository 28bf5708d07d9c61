"""Checkpoints: weights with the model config, normalisation statistics and feature-space id.

File layout (``torch.save`` of plain containers; loaded with ``weights_only=True``, so loading
a file never runs code)::

    {
      "format": "skillmemo.policy", "version": 1,
      "model_config": {...ModelConfig...},
      "state_dict": {...},                 # the inference (EMA) weights, normalisers included
      "normalization": {"obs": {"scale", "offset"}, "action": {"scale", "offset"}},
      "feature_space": "<16 hex>",         # fingerprint of the encoder; must match on load
      "train_config": {...} | None, "task_names": [...] | None, "extra": {...},
      "task_tokens": {"<task>": [tokens], ...} | None   # the task -> token map the model was trained with
    }

``task_tokens`` lets a policy refuse, by name, an environment that numbers its tasks in another
order than the demos did (:meth:`EGTSPolicy.check_task`); files written before it existed load
with no map, and then only the vocabulary range is checked.

On load the fingerprint is recomputed from the loaded encoder and compared with the stored one,
so a corrupted or edited file is refused rather than silently producing keys in another space.
"""

from __future__ import annotations

import os
import pickle
import warnings
from dataclasses import dataclass, field
from typing import Any

import torch

from .config import ModelConfig, TrainConfig
from .model import EGTSPolicy

FORMAT = "skillmemo.policy"
VERSION = 1


@dataclass
class CheckpointMeta:
    model_config: ModelConfig
    feature_space: str
    train_config: TrainConfig | None = None
    task_names: list[str] | None = None
    task_tokens: dict[str, list[int]] | None = None
    normalization: dict = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


def save_checkpoint(
    path: str | os.PathLike,
    policy: EGTSPolicy,
    train_config: TrainConfig | None = None,
    task_names: list[str] | None = None,
    extra: dict[str, Any] | None = None,
) -> str:
    """Write ``policy`` (use the EMA copy) to ``path`` atomically; returns the feature-space id."""
    fs = policy.feature_space()
    blob = {
        "format": FORMAT,
        "version": VERSION,
        "model_config": policy.cfg.to_dict(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in policy.state_dict().items()},
        "normalization": {"obs": policy.encoder.obs_norm.stats(), "action": policy.action_norm.stats()},
        "feature_space": fs,
        "train_config": train_config.to_dict() if train_config is not None else None,
        "task_names": list(task_names) if task_names is not None else None,
        "extra": dict(extra or {}),
        "task_tokens": ({t: list(v) for t, v in policy.trained_tasks.items()} if policy.trained_tasks is not None else None),
    }
    path = os.fspath(path)
    tmp = f"{path}.tmp-{os.getpid()}"
    torch.save(blob, tmp)
    os.replace(tmp, path)
    return fs


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0]}" if text else type(e).__name__


def load_checkpoint(path: str | os.PathLike) -> tuple[EGTSPolicy, CheckpointMeta]:
    """Rebuild the policy in eval mode; raises ValueError if the file is not a valid checkpoint."""
    try:
        with warnings.catch_warnings():  # a foreign pickle's protocol warning would precede the one-line error
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            blob = torch.load(os.fspath(path), map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, EOFError, RuntimeError) as e:  # not a torch file, a foreign zip, a cut-off copy
        raise ValueError(f"{path}: not a {FORMAT} checkpoint (torch.load: {type(e).__name__}); "
                         "skillmemo-policy train writes one") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} checkpoint")
    if blob.get("version") != VERSION:
        raise ValueError(f"{path}: checkpoint version {blob.get('version')!r}, this code reads {VERSION}")
    missing = [k for k, t in (("model_config", dict), ("state_dict", dict), ("feature_space", str)) if not isinstance(blob.get(k), t)]
    if missing:
        raise ValueError(f"{path}: not a {FORMAT} checkpoint (no {', '.join(missing)})")
    mc = dict(blob["model_config"])
    # files written before ModelConfig.prediction existed were all epsilon-prediction models
    mc.setdefault("prediction", "epsilon")
    try:
        cfg = ModelConfig.from_dict(mc)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: not a {FORMAT} checkpoint (model_config: {_first_line(e)})") from None
    policy = EGTSPolicy(cfg)
    try:
        policy.load_state_dict(blob["state_dict"], strict=True)
    except RuntimeError as e:  # missing, unexpected or mis-shaped weights
        raise ValueError(f"{path}: not a {FORMAT} checkpoint (state_dict: {_first_line(e)})") from None
    policy.eval()
    fs = policy.feature_space()
    if fs != blob["feature_space"]:
        raise ValueError(f"{path}: encoder fingerprint {fs} != stored feature_space {blob['feature_space']}")
    tt = blob.get("task_tokens")
    policy.trained_tasks = {str(t): tuple(int(x) for x in v) for t, v in tt.items()} if tt is not None else None
    tc = blob.get("train_config")
    meta = CheckpointMeta(
        model_config=cfg,
        feature_space=fs,
        train_config=TrainConfig.from_dict(tc) if tc is not None else None,
        task_names=blob.get("task_names"),
        task_tokens={t: list(v) for t, v in policy.trained_tasks.items()} if policy.trained_tasks is not None else None,
        normalization=blob.get("normalization", {}),
        extra=blob.get("extra", {}),
    )
    return policy, meta
