"""Attention on CPU at the shapes of packed rows: PyTorch's fused attention against the
matmul attention of train.tree_attention, forward and backward, in the same process.

    .venv/bin/python benchmarks/bench_attention.py [--dtypes bf16,fp32] [--reps 10]

SmolLM2-135M's heads (9 query heads, 3 key-value heads, 64 dimensions). Shapes: a row's
root, attending causally to itself (a navigation prompt is 300-450 tokens, an MEV prompt
500-560), and a row's branch block, its ~100 branch tokens attending to the ~500 tokens
of the row through the tree mask. Both sides get the same inputs and mask; the fused
side repeats nothing (``enable_gqa``). Each line: milliseconds per forward and backward
pass of one layer's attention, and fused / matmul (above 1: the matmul attention is
faster). Shapes run round-robin, the reported time is the median.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn.functional as F

from dvvln.train.tree_attention import attend

SHAPES = [(128, 128), (256, 256), (400, 400), (512, 512), (540, 540), (1024, 1024), (100, 500), (30, 500)]
DTYPES = {"bf16": torch.bfloat16, "fp32": torch.float32}


def case(queries: int, keys: int, dtype: torch.dtype):
    """The fused and the matmul pass over the same (queries x keys) block."""
    torch.manual_seed(0)
    q = torch.randn(1, 9, queries, 64, dtype=dtype, requires_grad=True)
    k, v = (torch.randn(1, 3, keys, 64, dtype=dtype, requires_grad=True) for _ in range(2))
    mask = torch.ones((queries, keys), dtype=torch.bool).tril(keys - queries)  # causal, aligned at the end

    def fused():
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=0.125, enable_gqa=True)
        out.float().sum().backward()

    def matmul():
        attend(q, k, v, mask, 0.125).float().sum().backward()

    return fused, matmul


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dtypes", default="bf16,fp32", help="comma list of bf16, fp32")
    parser.add_argument("--reps", type=int, default=10)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"{torch.get_num_threads()} threads; ms per forward+backward of one layer's attention")
    for name in args.dtypes.split(","):
        runs = {shape: case(*shape, DTYPES[name]) for shape in SHAPES}
        times = {(shape, side): [] for shape in SHAPES for side in (0, 1)}
        for shape, fns in runs.items():  # warm-up
            for fn in fns:
                fn()
        for _ in range(args.reps):
            for shape, fns in runs.items():
                for side, fn in enumerate(fns):
                    started = time.perf_counter()
                    fn()
                    times[(shape, side)].append(time.perf_counter() - started)
        for queries, keys in SHAPES:
            fused = statistics.median(times[((queries, keys), 0)]) * 1000
            matmul = statistics.median(times[((queries, keys), 1)]) * 1000
            print(f"{name} {queries:5d} x {keys:5d}  fused {fused:7.1f} ms  matmul {matmul:7.1f} ms  "
                  f"fused/matmul {fused / matmul:5.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
