"""One process, or several under `torchrun` (DistributedDataParallel).

`torchrun` sets RANK, WORLD_SIZE, LOCAL_RANK (and MASTER_ADDR/PORT); without them the run is one
process. The process group is gloo on the CPU and nccl on CUDA (each rank its LOCAL_RANK's GPU).

**The same result at any process count.** A step's global batch of B samples is drawn by every
rank alike (the same seeded generator) and cut into ``M = world_size × micro_batches``
micro-batches of B / M; micro-batch m's flow-matching noise comes from its own generator, seeded
by (stage seed, step, m), so the numbers a sample sees do not depend on which process computes it.
Each rank's loss is the mean of its micro-batches' losses; DDP averages the gradients over the
ranks, so the step's gradient is the mean over all M micro-batches — what one process computes
with ``micro_batches = M``. Only the floating-point summation order differs (the all-reduce).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1

    def wrap(self, module: nn.Module) -> nn.Module:
        """``module`` on the device, inside DDP when there are several processes."""
        module.to(self.device)
        if not self.active:
            return module
        # Every parameter takes part in every step (the world model's null context token too: it
        # is mixed in by the keep mask); were one left out, DDP would fail the step, not skip it.
        return nn.parallel.DistributedDataParallel(module)

    def mean(self, value: float) -> float:
        """The mean of ``value`` over the ranks (a logged loss)."""
        if not self.active:
            return value
        t = torch.tensor([value], dtype=torch.float64, device=self.device)
        dist.all_reduce(t)
        return float(t.item()) / self.world

    def broadcast(self, obj):
        """Rank 0's ``obj`` on every rank."""
        if not self.active:
            return obj
        box = [obj]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def barrier(self) -> None:
        if self.active:
            dist.barrier()


def setup(device: str) -> Dist:
    """The process's place in the run, from the launcher's environment; initialises the group."""
    if device not in ("cpu", "cuda"):
        raise ValueError(f"--device {device!r}: cpu or cuda")
    if device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda: no CUDA device is available to torch")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = torch.device("cuda", local) if device == "cuda" else torch.device("cpu")
    if device == "cuda":
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device == "cuda" else "gloo", rank=rank, world_size=world)
    return Dist(rank, world, local, dev)


def teardown(d: Dist) -> None:
    if d.active and dist.is_initialized():
        dist.destroy_process_group()
