"""How much slower a greedy decision gets when another CPU-heavy process shares the
machine, under each thread policy of the local backend (target: at most about 3x with
the policy dvvln uses).

    python benchmarks/bench_shared_cpu.py [--episodes 2] [--policies default,passive,one-thread,dvvln]

Each policy runs in fresh processes, because OpenMP reads its wait policy once, when
torch loads: ``default`` is torch's own (one thread per core, threads spin while they
wait for work), ``passive`` sets ``OMP_WAIT_POLICY=PASSIVE`` (waiting threads sleep),
``one-thread`` runs on one thread, and ``dvvln`` is what the command line does when
nothing is set (dvvln.llm.threads). For each policy the same greedy episodes of a small
synthetic world run with the embedded model and its ``world`` adapter, first alone and
then beside a competing process (a torch matrix-product loop on every core, as a
second training or evaluation job would be). Every line gives seconds per decision
and the ratio shared/alone; alone times are also compared with the default policy's.
The last line is the ratio for the ``dvvln`` policy.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

POLICIES = {
    "default": {},
    "passive": {"OMP_WAIT_POLICY": "PASSIVE"},
    "one-thread": {"OMP_NUM_THREADS": "1"},
    "dvvln": None,  # the command line's own choice (dvvln.llm.threads)
}
HOG = ("import torch\n"
       "a = torch.randn(768, 768)\n"
       "while True:\n"
       "    a = torch.tanh(a @ a)\n")


def worker(world: Path, episodes: int, out: Path) -> None:
    """Greedy episodes in this process; prints {"seconds", "decisions"}."""
    if os.environ.get("DVVLN_BENCH_POLICY") == "dvvln":
        from dvvln.llm.threads import apply_thread_policy

        apply_thread_policy()
    from dvvln.eval.backends import BackendSpec, build_backend
    from dvvln.eval.experiments import run_one
    from dvvln.eval.setup import EvalSettings, load_eval_data

    settings = EvalSettings(dataset="r2r", split="val_unseen", limit=episodes, selector="greedy",
                            backend=BackendSpec.of("hf", None, "world"))
    data = load_eval_data(world, settings)
    backend = build_backend(settings.backend)
    began = time.perf_counter()
    metrics = run_one(backend, data, settings, out)
    seconds = time.perf_counter() - began
    print(json.dumps({"seconds": seconds, "decisions": metrics["decisions"]}))


def measure(policy: str, world: Path, episodes: int, shared: bool) -> float:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
    env.update(POLICIES[policy] or {})
    env["DVVLN_BENCH_POLICY"] = policy
    hog = None
    if shared:
        hog_env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
        hog = subprocess.Popen([sys.executable, "-c", HOG], env=hog_env)
        time.sleep(3.0)  # let it load torch and start spinning
    try:
        with tempfile.TemporaryDirectory() as out:
            done = subprocess.run([sys.executable, __file__, "--worker", "--world", str(world), "--episodes",
                                   str(episodes), "--out", out], env=env, capture_output=True, text=True, check=True)
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    result = json.loads(done.stdout.strip().splitlines()[-1])
    return result["seconds"] / max(1, result["decisions"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--policies", default=",".join(POLICIES))
    parser.add_argument("--world", type=Path, default=None, help="A world folder (default: built, seed 0, tiny).")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args.world, args.episodes, args.out)
        return
    policies = [p.strip() for p in args.policies.split(",") if p.strip()]
    unknown = [p for p in policies if p not in POLICIES]
    if unknown:
        parser.error(f"unknown policies {unknown}: expected some of {list(POLICIES)}")
    with tempfile.TemporaryDirectory() as scratch:
        world = args.world
        if world is None:
            from dvvln.world import WorldConfig, build_world

            world = Path(scratch) / "world"
            build_world(world, 0, WorldConfig.tiny())
        print(f"cpu cores: {os.cpu_count()}; {args.episodes} greedy episodes per run, embedded model, world adapter")
        alone_default = None
        ratios = {}
        for policy in policies:
            alone = measure(policy, world, args.episodes, shared=False)
            shared = measure(policy, world, args.episodes, shared=True)
            if policy == "default":
                alone_default = alone
            ratios[policy] = shared / alone
            versus = f", alone vs default alone {alone / alone_default:.2f}x" if alone_default else ""
            print(f"{policy:>10}: alone {alone:.3f} s/decision, shared {shared:.3f} s/decision, "
                  f"shared/alone {shared / alone:.2f}x{versus}")
        if "dvvln" in ratios:
            print(f"shared/alone with the dvvln policy: {ratios['dvvln']:.2f}")


if __name__ == "__main__":
    main()
