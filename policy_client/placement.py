"""Where training runs: the device, and the process group of a ``torchrun`` launch.

One code path for every device: ``--device auto|cpu|cuda|cuda:N`` (:func:`resolve_device`).
Several processes come from ``torchrun`` (no launcher of our own)::

    torchrun --standalone --nproc-per-node 2 -m skillmemo.policy_client train --demos d --out p.pt   # one machine
    torchrun --nnodes 2 --node-rank R --rdzv-backend c10d --rdzv-endpoint HOST:29500 \\
        --nproc-per-node 4 -m skillmemo.policy_client train ...                                      # several

:func:`process_group` joins the group torchrun describes in the environment (gloo on the CPU,
nccl on CUDA).  The data-parallel scheme (``Trainer``): every rank holds the same sampler state
and draws the *global* batch (indices and diffusion noise), then takes its own contiguous
shard; gradients are averaged with one all-reduce.  So the world size is a choice of how to
compute, not of what: a run resumes under another world size, and 2 processes with global
batch B follow 1 process with batch B up to float summation order.  The gate statistics that a
loss takes over the batch (load balancing, z-loss, PID) are computed on the gathered global
gate (:meth:`Group.gather`), not per shard.

Why not ``DistributedDataParallel``: the loss is ``policy.loss`` plus gate terms on gathered
statistics, not a ``forward()``; an explicit all-reduce of the gradients after ``backward`` is
the same arithmetic with nothing hidden.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

log = logging.getLogger(__name__)


class DeviceError(ValueError):
    """A device that this machine does not have; the message is one line."""


def _env_int(name: str, default: int) -> int:
    v = os.environ.get(name)
    return default if v in (None, "") else int(v)


def resolve_device(spec: str) -> torch.device:
    """``auto`` -> the GPU when there is one (logged), else the CPU; ``cuda`` under torchrun ->
    ``cuda:LOCAL_RANK``; :class:`DeviceError` for a GPU this machine lacks."""
    local = _env_int("LOCAL_RANK", 0)
    if spec == "auto":
        dev = torch.device(f"cuda:{local}") if torch.cuda.is_available() else torch.device("cpu")
        log.info("device auto: training on %s%s", dev, f" ({torch.cuda.get_device_name(dev)})" if dev.type == "cuda" else
                 " (no CUDA GPU found)")
        return dev
    if spec == "cpu":
        return torch.device("cpu")
    if not spec.startswith("cuda"):
        raise DeviceError(f"--device {spec!r}: must be auto, cpu, cuda or cuda:N")
    if not torch.cuda.is_available():
        built = f"built with CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise DeviceError(f"--device {spec}: this machine has no CUDA GPU (torch {torch.__version__}, {built}); "
                          "use --device cpu or auto")
    idx = int(spec[5:]) if spec.startswith("cuda:") else local
    if idx >= torch.cuda.device_count():
        raise DeviceError(f"--device {spec}: cuda:{idx} does not exist ({torch.cuda.device_count()} GPU(s) here)")
    return torch.device(f"cuda:{idx}")


@dataclass(frozen=True)
class Group:
    """This process's place in the data-parallel group (rank 0 of 1 when not under torchrun)."""

    rank: int = 0
    world: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def shard(self, batch: int) -> slice:
        """This rank's rows of a global batch of ``batch`` rows."""
        if batch % self.world:
            raise ValueError(f"TrainConfig.batch_size={batch} must be a multiple of the {self.world} processes")
        b = batch // self.world
        return slice(self.rank * b, (self.rank + 1) * b)

    def gather(self, x: torch.Tensor) -> torch.Tensor:
        """The global tensor, ranks' rows in rank order; gradients flow into this rank's rows only."""
        if self.world == 1:
            return x
        parts = [torch.empty_like(x) for _ in range(self.world)]
        dist.all_gather(parts, x.detach().contiguous())
        parts[self.rank] = x
        return torch.cat(parts)

    def average_gradients(self, params) -> None:
        """Replace each gradient by its mean over the ranks (one all-reduce of one flat buffer)."""
        if self.world == 1:
            return
        grads = [p.grad for p in params if p.grad is not None]  # the same set on every rank (same code path)
        if not grads:
            return
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat)
        flat.div_(self.world)
        i = 0
        for g in grads:
            g.copy_(flat[i:i + g.numel()].view_as(g))
            i += g.numel()

    def mean(self, value: float) -> float:
        """The mean of a per-rank number over the ranks (for logged values)."""
        if self.world == 1:
            return value
        t = torch.tensor([value], dtype=torch.float64)
        dist.all_reduce(t)
        return float(t[0]) / self.world

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()


def process_group(device: torch.device) -> Group:
    """The group torchrun set up in the environment (``WORLD_SIZE`` > 1), joined on first use;
    a single-process :class:`Group` otherwise."""
    world = _env_int("WORLD_SIZE", 1)
    if world <= 1 and not dist.is_initialized():
        return Group()
    if not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group(backend=backend)
        log.info("process group: rank %d of %d (%s)", dist.get_rank(), dist.get_world_size(), backend)
    return Group(rank=dist.get_rank(), world=dist.get_world_size())
