"""What a training or estimation worker needs from the executor seam (`vcrl.core.executor`).

Torch on one thread per job, declared to Ray as the task's one CPU, and the pinned CPU
arithmetic of `REPRODUCIBLE_ENV` in the worker's environment, on the local pool and on Ray.
"""

from __future__ import annotations

from vcrl.core.executor import WorkerSetup
from vcrl.training import REPRODUCIBLE_ENV


def torch_threads(threads: int) -> None:
    """Torch's thread pools of this worker at `threads` (intra-op every time, inter-op only while it may be set)."""
    import torch

    torch.set_num_threads(threads)
    # Inter-op threads can be set once, before torch's first parallel work: a worker that already has them is left be.
    if torch.get_num_interop_threads() != threads:
        torch.set_num_interop_threads(threads)


def torch_worker(threads: int = 1) -> WorkerSetup:
    """The setup of a worker that trains or estimates: `threads` torch threads and the reproducible environment."""
    return WorkerSetup(env=tuple(REPRODUCIBLE_ENV.items()), threads=threads, init=torch_threads)
