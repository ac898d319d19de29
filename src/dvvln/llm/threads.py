"""The command line's OpenMP wait policy, set before torch loads.

By default OpenMP threads spin while they wait for the next parallel region. A
greedy decision of the embedded model runs thousands of small regions, so on a CPU
shared with another busy process a spinning thread holds a core the other thread of
the same region needs: on 2 cores, beside one other torch process, a decision took
6.3 times as long as alone (``benchmarks/bench_shared_cpu.py``, docs/results.md).
With ``OMP_WAIT_POLICY=PASSIVE`` waiting threads sleep instead, and the same decision
is about as fast alone and much less slowed down shared. The policy is read once,
when torch loads its OpenMP runtime, so it must be set before ``import torch``; a
value the user set is kept.
"""

from __future__ import annotations

import os
from typing import MutableMapping, Optional

DEFAULT_WAIT_POLICY = "PASSIVE"


def apply_thread_policy(environ: Optional[MutableMapping[str, str]] = None) -> str:
    """Set ``OMP_WAIT_POLICY`` to PASSIVE unless it is set; returns the policy in force."""
    environ = os.environ if environ is None else environ
    return environ.setdefault("OMP_WAIT_POLICY", DEFAULT_WAIT_POLICY)
