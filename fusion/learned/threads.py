"""torch on one thread, the one way the package asks for it.

Inference and training of these small models are fastest on one thread, and far faster than two
threads competing with another process for two cores (seen here: 6 ms vs 1.2 s a trial); the rig's
loop owns one core; and every parallel worker taking one thread is what lets ``--workers`` change no
result.
"""

from __future__ import annotations

import torch


class one_thread:  # noqa: N801 - used as a function and as a context manager
    """``one_thread()``: torch on one thread from now on (a command, a worker process);
    ``with one_thread():``: for the block, torch's setting restored after (a benchmark, a test)."""

    def __init__(self) -> None:
        self._before = torch.get_num_threads()
        torch.set_num_threads(1)

    def __enter__(self) -> one_thread:
        return self

    def __exit__(self, *exc) -> None:
        torch.set_num_threads(self._before)
