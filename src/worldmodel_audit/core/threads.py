"""Thread limits for worker processes: the project parallelises across processes, never inside torch."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager


def limit_threads() -> None:
    """One torch thread in this process: two processes with default threads on two cores slow each other tenfold."""
    import torch

    torch.set_num_threads(1)


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """Run a block on one torch thread and restore the previous count afterwards."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
