"""torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR/PORT) -> a process group (gloo on the CPU,
NCCL on GPUs) and what the one trainer needs of it: each rank's share of every batch and the loss weight that
makes DDP's averaged gradient the whole batch's, results computed on rank 0 and sent to every rank, and
per-rank dropout seeds. Without torchrun (WORLD_SIZE unset or 1) every helper is the identity and no process
group exists, so single-process training runs exactly the code it ran before.

The semantics: `--batch-size` stays the number of windows per optimiser step over all processes. Every rank
shuffles the epoch with the same seeded generator, cuts the same batches, and takes its own contiguous
1/N share of each (np.array_split: sizes differ by at most one). Its loss is weighted by
N * share / batch, so the gradient DDP averages is the batch-mean gradient a single process computes
(exactly for per-window means; masked means over unknown targets are weighted by windows, not by known
entries). A share left empty by a batch smaller than N runs one window of the batch at weight 0, so every
rank takes part in every all-reduce.
"""

from __future__ import annotations

import contextlib
import inspect
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch
from torch import distributed as dist

from stipgraph.errors import InputError

T = TypeVar("T")


class PeerFailed(InputError):
    """Another rank (rank 0) failed in work it did for all ranks; the message is its error."""


class Shard:
    """This rank's share of each shuffled batch of an epoch, and the weight of its loss."""

    def __init__(self, rank: int, world_size: int):
        self.rank, self.world_size = rank, world_size
        self.weight = 1.0

    def batches(self, samples: Any, batch_size: int, rng: np.random.Generator) -> Iterator[dict[str, torch.Tensor]]:
        """The batches of one epoch of `samples` as every rank cuts them (shuffled with `rng`), this rank's share of
        each; `weight` is set for the batch just yielded."""
        order = samples.order(shuffle=True, rng=rng)
        for begin in range(0, len(order), batch_size):
            whole = order[begin : begin + batch_size]
            share = np.array_split(whole, self.world_size)[self.rank]
            self.weight = self.world_size * len(share) / len(whole)
            yield samples.batch(share if len(share) else whole[:1])

    def combine(self, loss: torch.Tensor) -> tuple[torch.Tensor, float]:
        """(this rank's weighted loss to backpropagate, the whole batch's loss, the same on every rank)."""
        weighted = loss * self.weight
        total = weighted.detach().clone()
        dist.all_reduce(total)
        return weighted, total.item() / self.world_size


@dataclass(frozen=True)
class Context:
    """Where this process stands: rank, number of processes, rank on its node, backend (None: one process)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None

    @property
    def active(self) -> bool:
        """True under torchrun with more than one process."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the one process that writes the run folder."""
        return self.rank == 0

    def describe(self) -> str:
        """For train.log: '' for one process, else ' on N processes (backend)'."""
        return f" on {self.world_size} processes ({self.backend})" if self.active else ""

    def device(self, device: str) -> str:
        """The device of this rank: a bare 'cuda' becomes this rank's GPU, cuda:LOCAL_RANK."""
        return f"cuda:{self.local_rank}" if self.active and device == "cuda" else device

    def wrap(self, model: torch.nn.Module, probe: Callable[[], torch.Tensor]) -> torch.nn.Module:
        """The module to train: DistributedDataParallel over `model` (which keeps its own state_dict), or `model`.
        `probe()` is the loss of one batch: parameters it leaves without a gradient (a head whose loss weight
        is 0) make DDP look for unused parameters at every step, as it must then."""
        if not self.active:
            return model
        parameter = next(model.parameters())
        cuda = parameter.device.type == "cuda"
        options: dict[str, Any] = {"find_unused_parameters": bool(unused_parameters(model, probe))}
        sync = "forward_sync_buffers" if "forward_sync_buffers" in DDP_PARAMETERS else "broadcast_buffers"
        options[sync] = False  # buffers (feature statistics) are set alike on every rank and never change
        return torch.nn.parallel.DistributedDataParallel(model, device_ids=[parameter.device.index] if cuda else None,
                                                         **options)

    def shard(self) -> Shard | None:
        """How this rank samples training batches (None: every batch whole)."""
        return Shard(self.rank, self.world_size) if self.active else None

    def seed_epoch(self, seed: int, epoch: int) -> None:
        """Seed this rank's torch generator (dropout, noise) from (seed, epoch, rank): ranks draw independent masks,
        and a resumed run draws what the uninterrupted one drew. One process: nothing (its state is in last.pt)."""
        if self.active:
            torch.manual_seed(int(np.random.SeedSequence([seed, epoch, self.rank]).generate_state(1)[0]))

    def from_main(self, compute: Callable[[], T]) -> T:
        """`compute()` on rank 0, its result sent to every rank; an error there is raised on every rank (rank 0's
        own, PeerFailed with its message elsewhere). One process: `compute()`."""
        if not self.active:
            return compute()
        message: list[Any] = [None]
        error: BaseException | None = None
        if self.is_main:
            try:
                message[0] = ("ok", compute())
            except Exception as caught:  # noqa: BLE001 - any error is sent on, so no rank waits for a result
                error = caught
                message[0] = ("error", str(caught))
        dist.broadcast_object_list(message, src=0)
        status, value = message[0]
        if error is not None:
            raise error
        if status == "error":
            raise PeerFailed(f"rank 0 stopped: {value}")
        return value


SINGLE = Context()
DDP_PARAMETERS = frozenset(inspect.signature(torch.nn.parallel.DistributedDataParallel).parameters)


def unused_parameters(model: torch.nn.Module, probe: Callable[[], torch.Tensor]) -> list[str]:
    """Names of the trainable parameters `probe().backward()` gives no gradient; the torch generators and every
    gradient are left as they were found (none)."""
    devices = [p.device.index for p in model.parameters() if p.device.type == "cuda"][:1]
    with torch.random.fork_rng(devices=devices):
        model.train()
        probe().backward()
    unused = [name for name, p in model.named_parameters() if p.requires_grad and p.grad is None]
    model.zero_grad(set_to_none=True)
    return unused


def environment(environ: dict[str, str] | None = None) -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's variables; (0, 1, 0) without them."""
    environ = os.environ if environ is None else environ
    try:
        return tuple(int(environ.get(name, default)) for name, default in  # type: ignore[return-value]
                     (("RANK", "0"), ("WORLD_SIZE", "1"), ("LOCAL_RANK", "0")))
    except ValueError:
        raise InputError("RANK, WORLD_SIZE and LOCAL_RANK must be whole numbers (as torchrun sets them)") from None


def is_main_process() -> bool:
    """Whether this process is rank 0 (or the only one), from the environment alone."""
    return environment()[0] == 0


@contextlib.contextmanager
def session(device: str) -> Iterator[Context]:
    """The process group of a torchrun launch for the length of a run (gloo, or NCCL for a CUDA device), torn down
    after; a group the caller already made is used as it is and left up. One process: `SINGLE`."""
    if dist.is_available() and dist.is_initialized():
        yield Context(dist.get_rank(), dist.get_world_size(), environment()[2], dist.get_backend())
        return
    rank, world_size, local_rank = environment()
    if world_size <= 1:
        yield SINGLE
        return
    if not dist.is_available():
        raise InputError("this torch build has no torch.distributed; train with one process")
    backend = "nccl" if device.startswith("cuda") else "gloo"
    if backend == "nccl":
        if not torch.cuda.is_available() or local_rank >= torch.cuda.device_count():
            raise InputError(f"rank {rank} needs GPU {local_rank}, but this node has {torch.cuda.device_count()}")
        torch.cuda.set_device(local_rank)
    dist.init_process_group(backend, init_method="env://", rank=rank, world_size=world_size)
    try:
        yield Context(rank, world_size, local_rank, backend)
        dist.barrier()
    finally:
        dist.destroy_process_group()
