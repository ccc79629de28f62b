"""Where a training or evaluation process runs: the device (:func:`resolve_device`) and, under
``torchrun``, the process group (:func:`init_distributed`: gloo on CPU, nccl on CUDA)."""

from __future__ import annotations

import atexit
import os
import sys
from dataclasses import dataclass

import torch

from training.cores import usable_cores

__all__ = ["Dist", "finish_distributed", "init_distributed", "loader_workers", "resolve_device"]

#: whether this process's group was created by :func:`init_distributed` (then it is ours to end)
_OWN_GROUP = False


@dataclass
class Dist:
    """This process's place in the job: ``rank`` of ``world`` processes, ``local_rank`` on its machine."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """Rank 0: the process that writes logs and checkpoints."""
        return self.rank == 0


def _destroy_group() -> None:
    import torch.distributed as dist

    if dist.is_initialized():
        dist.destroy_process_group()


def init_distributed(dev: torch.device) -> Dist:
    """Join the process group torchrun describes (nothing to do for a single process): nccl for
    CUDA devices, gloo for CPU. A group created here is destroyed when the interpreter exits
    (``atexit``), while Python is still whole: left to the interpreter's own teardown, gloo's worker
    threads can abort the process (SIGABRT, "terminate called without an active exception") after
    the training has finished. A group the caller made is left to the caller."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as dist

    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        global _OWN_GROUP
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
        _OWN_GROUP = True
        atexit.register(_destroy_group)
    return Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def finish_distributed() -> None:
    """End a torchrun worker whose work is done and written (``jam train``'s last step; nothing to
    do without a group of :func:`init_distributed`'s): wait for every rank at a barrier, so no
    process leaves while another still uses the group, flush Python's streams and leave with
    ``os._exit(0)``, skipping the group's destruction and the interpreter's teardown. Why: gloo's
    threads can abort a finished rank there (SIGABRT, "terminate called without an active
    exception"; pytorch/pytorch#190489 and #179291), which failed ``test_torchrun_two_processes_gloo``
    in two loaded fresh-clone runs after its run folder was complete, the second one with the
    group already destroyed at exit (``atexit``). Past the barrier nothing is in flight and every
    file is closed, so the operating system's cleanup loses nothing."""
    import torch.distributed as dist

    if not (_OWN_GROUP and dist.is_initialized()):
        return
    dist.barrier()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def resolve_device(device: str, local_rank: int = 0) -> torch.device:
    """``cpu``, ``cuda``, ``cuda:N`` or ``auto`` (CUDA when available). Under torchrun, ``cuda``
    means this process's local GPU."""
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r}: CUDA is not available on this machine (use --device cpu)")
        if device == "cuda":
            device = f"cuda:{local_rank}"
    elif device != "cpu":
        raise ValueError(f"device {device!r}: use cpu, cuda, cuda:N or auto")
    return torch.device(device)


def use_bf16(setting: bool | str, dev: torch.device) -> bool:
    """Whether the forward pass runs under bf16 autocast: ``setting`` when it is a bool (the user's
    override); for ``"auto"``, where it pays: a CUDA device that supports bf16, or a CPU whose
    measured bf16 matmul beats fp32 by 1.2x (:func:`predictor.mha_jam.probe_bf16`: AMX machines run
    it ~6x faster, CPUs without AMX or avx512_bf16 ~4x slower)."""
    return bf16_choice(setting, dev)[0]


def bf16_choice(setting: bool | str, dev: torch.device) -> tuple[bool, str]:
    """:func:`use_bf16`'s answer and why, in words (``jam train`` prints it: a run's numbers depend
    on its precision, and ``"auto"`` decides it per machine)."""
    if isinstance(setting, bool):
        return setting, f"bf16={str(setting).lower()} set"
    if setting != "auto":
        raise ValueError(f"bf16 must be true, false or 'auto', got {setting!r}")
    if dev.type == "cuda":
        ok = bool(torch.cuda.is_bf16_supported())
        return ok, f"bf16=auto: this CUDA device {'supports' if ok else 'does not support'} bf16"
    if dev.type != "cpu":
        return False, f"bf16=auto: float32 on {dev.type}"
    from predictor.mha_jam import probe_bf16

    p = probe_bf16()
    return bool(p["use_bf16"]), (f"bf16=auto: measured bf16 matmul {p['bf16_gflops']:.0f} against fp32 "
                                 f"{p['fp32_gflops']:.0f} GFLOP/s; --set bf16=false or true overrides")


def loader_workers(setting: int | str, dev: torch.device, local_world: int | None = None) -> tuple[int, str]:
    """DataLoader worker processes for ``TrainConfig.num_workers`` and why, in words: ``setting``
    when it is a number; for ``"auto"``, 2 on CUDA (the step does not run on the cores), and on a
    CPU the cores left over by the ``local_world`` training processes on this machine (torchrun's
    ``LOCAL_WORLD_SIZE``, else 1) at ``torch.get_num_threads()`` compute threads each, at most 2,
    so 0 (load in the training process) when the threads take every core: a worker on a core the
    step's threads use preempts one of them, and the step waits for the slowest thread."""
    if setting != "auto":
        return int(setting), f"num_workers={setting} set"
    if dev.type != "cpu":
        return 2, f"num_workers=auto: 2 on {dev.type}"
    if local_world is None:
        local_world = int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
    cores, threads = usable_cores(), torch.get_num_threads()
    spare = cores - max(1, local_world) * threads
    n = max(0, min(2, spare))
    procs = f"{local_world} processes x {threads}" if local_world > 1 else f"{threads}"
    return n, (f"num_workers=auto: {cores} cores, {procs} compute threads, {max(spare, 0)} spare; "
               f"--set num_workers=N overrides")
