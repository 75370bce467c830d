"""Data-parallel training across processes and machines (torch DDP, launched by ``torchrun``).

``torchrun --nproc-per-node N -m core train ...`` starts N copies of the command with ``RANK``,
``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR`` and ``MASTER_PORT`` in their environment;
:func:`context` reads them and :meth:`DistContext.init` joins the process group (gloo on the CPU,
nccl on CUDA) with a timeout, so a lost peer ends the job with an error instead of a hang. With
``WORLD_SIZE`` unset or 1 nothing here is used and training is the single-process path.

What makes N processes with per-process batch B equal one process with batch N*B:

- :class:`ShardedBatchSampler`: every rank draws the *global* batch of N*B keys that the
  single-process :class:`core.data.StreamBatchSampler` draws at that iteration and keeps its
  disjoint slice ``[rank*B, (rank+1)*B)``. Items depend on (seed, epoch, index) only.
- DDP averages the gradients of the per-rank mean losses: the mean over the global batch.
- :class:`GlobalBatchNorm` replaces batch norm so that its statistics are those of the global
  batch (two all-reduces per layer and forward, differentiable); torch's ``SyncBatchNorm``
  does the same on GPUs only.

Timeouts: ``NS_DIST_TIMEOUT`` (seconds, default :data:`DEFAULT_TIMEOUT`) bounds every collective,
the barrier at which ranks wait while rank 0 validates included.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import torch
from torch import nn

#: Seconds a collective (and a barrier during rank 0's validation) may wait for the others.
DEFAULT_TIMEOUT = 1800.0
TIMEOUT_ENV = "NS_DIST_TIMEOUT"

#: Words in the messages of collectives that lost a peer (gloo, nccl, the TCP store).
_LOST_PEER = (
    "gloo",
    "nccl",
    "connection",
    "timed out",
    "timeout",
    "closed by peer",
    "broken pipe",
    "store",
    "socket",
    "reset by peer",
    "process group",
)


@dataclass(frozen=True)
class DistContext:
    """Where this process sits in a torchrun job (rank 0 of 1 outside of one)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def device(self, requested: torch.device) -> torch.device:
        """This rank's device: on CUDA the GPU of its local rank (one process per GPU)."""
        if self.enabled and requested.type == "cuda":
            return torch.device("cuda", self.local_rank % max(1, torch.cuda.device_count()))
        return requested

    def init(self, device: torch.device) -> None:
        """Join the job's process group (idempotent): nccl for CUDA, gloo for the CPU."""
        import torch.distributed as dist

        if not self.enabled or dist.is_initialized():
            return
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group(
            backend="nccl" if device.type == "cuda" else "gloo",
            timeout=timedelta(seconds=timeout_seconds()),
            rank=self.rank,
            world_size=self.world_size,
        )

    def barrier(self) -> None:
        if self.enabled:
            import torch.distributed as dist

            dist.barrier()

    def all_gather_object(self, obj: Any) -> list[Any]:
        """One object per rank (pickled through the group); ``[obj]`` outside a job."""
        if not self.enabled:
            return [obj]
        import torch.distributed as dist

        out: list[Any] = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def broadcast_object(self, obj: Any) -> Any:
        """Rank 0's ``obj`` on every rank."""
        if not self.enabled:
            return obj
        import torch.distributed as dist

        box = [obj]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def all_reduce(self, tensor: torch.Tensor, op: str = "sum") -> torch.Tensor:
        """``tensor`` reduced over the ranks in place (sum or max)."""
        if self.enabled:
            import torch.distributed as dist

            dist.all_reduce(tensor, op=dist.ReduceOp.MAX if op == "max" else dist.ReduceOp.SUM)
        return tensor

    def shutdown(self) -> None:
        import torch.distributed as dist

        if self.enabled and dist.is_initialized():
            dist.destroy_process_group()


def timeout_seconds() -> float:
    text = os.environ.get(TIMEOUT_ENV)
    if not text:
        return DEFAULT_TIMEOUT
    value = float(text)
    if not value > 0:
        raise ValueError(f"{TIMEOUT_ENV}={text!r}: expected a positive number of seconds")
    return value


def context(environ: dict[str, str] | None = None) -> DistContext:
    """The torchrun environment (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``) of this process."""
    env = os.environ if environ is None else environ
    world = int(env.get("WORLD_SIZE", "1") or 1)
    if world <= 1:
        return DistContext()
    rank = int(env["RANK"])
    local = int(env.get("LOCAL_RANK", rank))
    if not 0 <= rank < world:
        raise ValueError(f"RANK={rank} outside WORLD_SIZE={world}")
    return DistContext(rank, world, local)


def is_lost_peer(error: BaseException) -> bool:
    """Whether ``error`` is a collective that failed because another rank went away."""
    import torch.distributed as dist

    dist_error = getattr(dist, "DistError", None)
    if dist_error is not None and isinstance(error, dist_error):
        return True
    text = str(error).lower()
    return isinstance(error, RuntimeError) and any(word in text for word in _LOST_PEER)


class ShardedBatchSampler:
    """Rank ``rank``'s slice of each global batch of ``sampler`` (a batch sampler whose batches
    hold ``world_size * B`` keys): keys ``[rank*B, (rank+1)*B)``, disjoint across ranks and
    together the global batch."""

    def __init__(self, sampler: Any, rank: int, world_size: int) -> None:
        if sampler.batch_size % world_size:
            raise ValueError(
                f"global batch {sampler.batch_size} is not divisible by {world_size} ranks"
            )
        self.sampler, self.rank, self.world_size = sampler, rank, world_size
        self.per_rank = sampler.batch_size // world_size

    def __len__(self) -> int:
        return len(self.sampler)

    def __iter__(self) -> Iterator[list[Any]]:
        lo = self.rank * self.per_rank
        for batch in self.sampler:
            yield batch[lo : lo + self.per_rank]


class GlobalBatchNorm(nn.modules.batchnorm._BatchNorm):
    """Batch norm over the global batch of a DDP job, on any device (gloo included).

    In training mode inside a process group of more than one rank, the mean and the (biased)
    variance are the global batch's, computed in two passes (sum, then sum of squared
    deviations), each one differentiable all-reduce, so gradients flow to every rank's inputs as
    in one process; running statistics get the unbiased global variance. Elsewhere (eval mode,
    one process) it is plain batch norm. State dict keys are those of the module it replaces.
    """

    def _check_input_dim(self, input: torch.Tensor) -> None:
        if input.dim() < 2:
            raise ValueError(f"expected at least 2D input (got {input.dim()}D input)")

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        import torch.distributed as dist

        sync = (
            self.training
            and dist.is_available()
            and dist.is_initialized()
            and dist.get_world_size() > 1
        )
        if not sync:
            return super().forward(input)
        all_reduce = _AllReduceSum.apply
        self._check_input_dim(input)
        c = input.shape[1]
        dims = [0, *range(2, input.dim())]
        shape = [1, c] + [1] * (input.dim() - 2)
        count = torch.tensor([input.numel() // c], dtype=input.dtype, device=input.device)
        first = all_reduce(torch.cat([input.sum(dims), count]))
        n = first[c]
        mean = first[:c] / n
        centred = input - mean.view(shape)
        var = all_reduce((centred * centred).sum(dims)) / n
        if self.track_running_stats and self.running_mean is not None:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = (
                    1.0 / float(self.num_batches_tracked)
                    if self.momentum is None
                    else self.momentum
                )
                unbiased = var.detach() * (n / (n - 1).clamp(min=1))
                self.running_mean.mul_(1 - m).add_(m * mean.detach())
                self.running_var.mul_(1 - m).add_(m * unbiased)
        out = centred * torch.rsqrt(var + self.eps).view(shape)
        if self.affine:
            out = out * self.weight.view(shape) + self.bias.view(shape)
        return out


class _AllReduceSum(torch.autograd.Function):
    """Sum over the ranks, differentiable: the gradient of each rank's input is the sum of the
    ranks' output gradients (every rank's loss used the sum)."""

    @staticmethod
    def forward(ctx: Any, tensor: torch.Tensor) -> torch.Tensor:
        import torch.distributed as dist

        out = tensor.clone()
        dist.all_reduce(out)
        return out

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        import torch.distributed as dist

        grad = grad.contiguous().clone()
        dist.all_reduce(grad)
        return grad


def convert_batchnorm(module: nn.Module) -> nn.Module:
    """``module`` with every BatchNorm1d/2d/3d replaced by :class:`GlobalBatchNorm` (same state)."""
    if isinstance(module, nn.modules.batchnorm._BatchNorm) and not isinstance(
        module, GlobalBatchNorm
    ):
        new = GlobalBatchNorm(
            module.num_features,
            module.eps,
            module.momentum,
            module.affine,
            module.track_running_stats,
        )
        new.load_state_dict(module.state_dict())
        new.train(module.training)
        return (
            new.to(next(iter(module.state_dict().values())).device) if module.state_dict() else new
        )
    for name, child in module.named_children():
        new_child = convert_batchnorm(child)
        if new_child is not child:
            setattr(module, name, new_child)
    return module


class StepModule(nn.Module):
    """The method's training step as a module's forward, so that DDP (which hooks ``forward``)
    sees it: ``forward(batch) = spec.training_step(model, batch)``."""

    def __init__(self, model: nn.Module, step: Any) -> None:
        super().__init__()
        self.model = model
        self._step = step

    def forward(self, batch: dict[str, Any]) -> Any:
        return self._step(self.model, batch)
