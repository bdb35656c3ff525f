"""Data-parallel training on torch.distributed: one process per rank, each with its own robots, seed and
simulator, every learning network kept identical on every rank.

A run is distributed when it is started by `torchrun` (which sets RANK, LOCAL_RANK and WORLD_SIZE):
`torchrun --nproc_per_node=N -m mujica.cli train ...`. Each rank steps its own `num_envs` robots (the
run's total is N x num_envs), on `cuda:LOCAL_RANK` where the run's device is CUDA (NCCL), else on the
CPU (gloo). The networks start from rank 0's weights; before every optimizer step each rank's
gradients are replaced by their mean over the ranks, so identical weights, identical gradients and
identical optimizer states stay identical. The normalizers (rsl_rl's EmpiricalNormalization) reduce
their statistics over the ranks themselves, and the scalars an update steers by (the KL of the
adaptive learning rate, P3O's J_C) are means over the ranks, so every rank takes the same decisions.

Every function here is the identity on a one-process `World`, so the single-process code path is the
distributed one with N = 1.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
from collections.abc import Iterable

import torch
import torch.distributed as dist

from mujica.config import JobError

RANK_STREAM = 1_000_003  # rank r's random streams are seeded seed + RANK_STREAM x r (rank 0's: a one-process run's)
TIMEOUT_S = 300  # a rank that waits this long for the others gives up (a dead peer is usually seen at once)


class RankLost(JobError):
    """A collective operation failed: another rank stopped or cannot be reached."""


class TorchCollectives:
    """The collectives of torch.distributed's default process group (NCCL or gloo)."""

    def all_reduce_sum(self, tensor: torch.Tensor) -> None:
        dist.all_reduce(tensor, op=dist.ReduceOp.SUM)

    def all_gather(self, tensor: torch.Tensor) -> list[torch.Tensor]:
        parts = [torch.empty_like(tensor) for _ in range(dist.get_world_size())]
        dist.all_gather(parts, tensor.contiguous())
        return parts

    def all_gather_object(self, obj) -> list:
        out = [None] * dist.get_world_size()
        dist.all_gather_object(out, obj)
        return out

    def broadcast(self, tensor: torch.Tensor) -> None:
        dist.broadcast(tensor, src=0)

    def barrier(self) -> None:
        dist.barrier()


@dataclasses.dataclass(frozen=True)
class World:
    """This process's place among the ranks, and the collectives that join them (torch.distributed's;
    a test may give another implementation of the same five operations)."""

    rank: int = 0
    local_rank: int = 0
    size: int = 1
    collectives: object = dataclasses.field(default_factory=TorchCollectives, compare=False, repr=False)

    @property
    def distributed(self) -> bool:
        return self.size > 1

    @property
    def leader(self) -> bool:
        """Rank 0: the one that writes logs, checkpoints and the policy file."""
        return self.rank == 0


def world_from_environment(environ: dict | None = None) -> World:
    """The `World` torchrun describes in RANK / LOCAL_RANK / WORLD_SIZE; one process without them."""
    env = os.environ if environ is None else environ
    if "WORLD_SIZE" not in env:
        return World()
    try:
        world = World(rank=int(env.get("RANK", "0")), local_rank=int(env.get("LOCAL_RANK", "0")),
                      size=int(env["WORLD_SIZE"]))
    except ValueError as error:
        raise JobError(f"torchrun's environment is not numbers: RANK/LOCAL_RANK/WORLD_SIZE ({error})") from None
    if world.size < 1 or not 0 <= world.rank < world.size or world.local_rank < 0:
        raise JobError(f"torchrun's environment is inconsistent: RANK={world.rank}, LOCAL_RANK={world.local_rank}, "
                       f"WORLD_SIZE={world.size}")
    return world


def rank_device(world: World, device: str) -> str:
    """The device this rank computes on: CUDA ranks take the GPU of their local rank."""
    if world.distributed and device.startswith("cuda"):
        return f"cuda:{world.local_rank}"
    return device


def init(world: World, device: str, timeout_s: float = TIMEOUT_S) -> None:
    """Join the process group (NCCL for CUDA devices, gloo for the CPU); nothing for one process."""
    if not world.distributed or not isinstance(world.collectives, TorchCollectives) or dist.is_initialized():
        return
    backend = "nccl" if device.startswith("cuda") else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(world.local_rank)
    dist.init_process_group(backend=backend, rank=world.rank, world_size=world.size,
                            timeout=datetime.timedelta(seconds=timeout_s))


def close(world: World) -> None:
    if world.distributed and isinstance(world.collectives, TorchCollectives) and dist.is_initialized():
        dist.destroy_process_group()


def _collective(world: World, what: str, call, *args, **kwargs):
    """Run one collective; a failure (a rank gone, a timeout) becomes one clear `RankLost`."""
    try:
        return call(*args, **kwargs)
    except (RuntimeError, dist.DistError) as error:
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise RankLost(f"rank {world.rank} of {world.size}: another rank stopped or cannot be reached during "
                       f"{what} ({first[:200]})") from error


def average_gradients(parameters: Iterable[torch.nn.Parameter], world: World) -> None:
    """Replace each parameter's gradient by its mean over the ranks (one flat all-reduce per dtype and
    device). Parameters without a gradient stay without one (a frozen actor is frozen on every rank:
    the ranks run the same code, so the same parameters have gradients everywhere)."""
    if not world.distributed:
        return
    groups: dict[tuple, list[torch.nn.Parameter]] = {}
    for p in parameters:
        if p.grad is not None:
            groups.setdefault((p.dtype, p.device), []).append(p)
    for group in groups.values():
        flat = torch.cat([p.grad.reshape(-1) for p in group])
        _collective(world, "the gradient all-reduce", world.collectives.all_reduce_sum, flat)
        flat /= world.size
        offset = 0
        for p in group:
            n = p.numel()
            p.grad.copy_(flat[offset:offset + n].view_as(p))
            offset += n


def broadcast_tensors(tensors: Iterable[torch.Tensor], world: World) -> None:
    """Give every rank rank 0's values, in place (networks, normalizer statistics, optimizer states)."""
    if not world.distributed:
        return
    for t in tensors:
        _collective(world, "a broadcast from rank 0", world.collectives.broadcast, t.data)


def module_tensors(module: torch.nn.Module) -> list[torch.Tensor]:
    """Every parameter and buffer of a module (a normalizer's mean, var and count are buffers)."""
    return [*module.parameters(), *module.buffers()]


def mean(x: torch.Tensor, world: World) -> torch.Tensor:
    """The mean over ranks of a tensor (a copy; the same value on every rank)."""
    if not world.distributed:
        return x
    out = x.detach().clone().float() if not x.is_floating_point() else x.detach().clone()
    _collective(world, "an all-reduce", world.collectives.all_reduce_sum, out)
    return out / world.size


def total(x: torch.Tensor, world: World) -> torch.Tensor:
    """The sum over ranks of a tensor (a copy)."""
    if not world.distributed:
        return x
    out = x.detach().clone()
    _collective(world, "an all-reduce", world.collectives.all_reduce_sum, out)
    return out


def gather_objects(obj, world: World) -> list:
    """Every rank's picklable object, in rank order, on every rank (environment and RNG states for a
    checkpoint; small log dicts)."""
    if not world.distributed:
        return [obj]
    return _collective(world, "an object all-gather", world.collectives.all_gather_object, obj)


def mean_logs(logs: dict[str, float], world: World) -> dict[str, float]:
    """A run's logged scalars: each the mean over the ranks, of the keys every rank has (a skill whose
    episodes ended on one rank only is left out); the logs themselves for one process."""
    if not world.distributed:
        return logs
    every = gather_objects(logs, world)
    shared = [k for k in every[0] if all(k in other for other in every)]
    return {k: sum(other[k] for other in every) / len(every) for k in shared}


def to_cpu(obj):
    """A copy of obj with every tensor on the CPU (through dicts, lists and tuples): what one rank sends
    another, whose GPU it may not have."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_cpu(v) for v in obj)
    return obj


def barrier(world: World) -> None:
    if world.distributed:
        _collective(world, "a barrier", world.collectives.barrier)


def fingerprint(tensors: Iterable[torch.Tensor]) -> int:
    """A checksum of tensors' exact bytes: equal on two ranks iff (almost surely) the values are identical."""
    import hashlib

    h = hashlib.sha256()
    for t in tensors:
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return int.from_bytes(h.digest()[:8], "little")


def check_identical(tensors: Iterable[torch.Tensor], world: World, what: str) -> None:
    """Raise when the ranks' copies of `what` differ (a guard after loading or a resume)."""
    prints = gather_objects(fingerprint(tensors), world)
    if len(set(prints)) > 1:
        raise JobError(f"{what} differ between ranks (fingerprints {prints}): the ranks would train apart")
