"""Wall time of a dual decision relative to a greedy one, on the same backend and the
same decisions, in one process (target: dual <= 2x greedy).

    python benchmarks/bench_decision.py --data DIR --split val_unseen --adapter world --episodes 8

Same decisions: every mode decides the identical contexts -- the states along the
episodes' reference paths (instruction, observation, history of expert moves) -- in
the same lock-step batches of ``--batch`` contexts, so trajectories that differ by mode
(a mode that stops early has fewer, cheaper decisions) cannot skew the ratio. Modes are
run interleaved, ``--rounds`` times, and the per-mode median is reported, with the
range of the per-round ratios (each round's time against the baseline of that round).

``--sharing all`` also runs each mode with the HF backend's cross-call prefix store
off (``within call``: only heads shared inside one call are prefilled once) and with
all prefix reuse off (``no reuse``), to show what each saves; ratios are against
greedy with everything on. The store is emptied before every run, so no mode starts
from the prompts another one left.

``expert %`` is how often a mode picked the expert's action at those states (teacher
forced step accuracy): on the same decisions it separates the selectors far more
tightly than SR over a few episodes. ``--episodes-mode`` adds the end-to-end measure
(whole episodes, s per decision actually taken).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from dvvln.cli.model import parse_autocast
from dvvln.env.agents import run_agent
from dvvln.env.nav_env import NavEnv
from dvvln.eval.backends import make_backend
from dvvln.eval.experiments import run_one
from dvvln.eval.setup import EvalSettings, load_eval_data, make_navigator


class ReferencePathFollower:
    """An env agent (reset/act) that takes the expert's move at every step, stop at the
    path's end, and keeps the navigator's decision context of every state it passes."""

    name = "reference-path"

    def __init__(self, navigator):
        self.navigator = navigator
        self.contexts: list = []
        self.expert: list[str] = []

    def reset(self, episodes) -> None:
        self.contexts, self.expert = [], []

    def act(self, env, indices, observations) -> list[str]:
        letters = []
        for context, index in zip(self.navigator.contexts(env, indices, observations), indices):
            path = env.states[index].episode.reference_path
            moves = env.states[index].moves
            nxt = path[moves + 1] if moves + 1 < len(path) else None
            observation = context.observation
            option = observation.option_for_viewpoint(nxt) or observation.option_for_viewpoint(None)
            self.contexts.append(context)
            self.expert.append(option.letter)
            letters.append(option.letter)
        return letters


def reference_contexts(data, navigator) -> tuple[list, list[str]]:
    """Decision contexts along the reference paths (one per step, stop included) and
    the expert's letter at each."""
    follower = ReferencePathFollower(navigator)
    run_agent(NavEnv(data.episodes, data.graphs, data.observer), follower)
    return follower.contexts, follower.expert


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", default=None)
    parser.add_argument("--dataset", default="r2r")
    parser.add_argument("--split", default="val_unseen")
    parser.add_argument("--adapter", default="none")
    parser.add_argument("--model", default=None)
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--batch", type=int, default=8, help="contexts decided together (lock-step width)")
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--batch-size", type=int, default=None,
                        help="hf: most rows (prompts x samples) decoded at once (the backend's batch_size)")
    parser.add_argument("--modes", default="greedy,dual,dual-ev,dual-adaptive")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--autocast", choices=("auto", "on", "off"), default="auto",
                        help="hf: bf16 autocast over fp32 weights (auto: on CPUs with native bf16)")
    parser.add_argument("--temperature", type=float, default=None,
                        help="candidate sampling temperature (default: dvvln eval's)")
    parser.add_argument("--backend", choices=("hf", "vllm"), default="hf",
                        help="vllm: in process, its own prefix cache (emptied before every run); --sharing on only")
    parser.add_argument("--eager", action="store_true", help="vllm: no graph compilation (saves minutes on a CPU)")
    parser.add_argument("--sharing", choices=("all", "on", "call", "off"), default="on")
    parser.add_argument("--episodes-mode", action="store_true", help="also time whole episodes")
    args = parser.parse_args()

    from dvvln.env.data_root import resolve_data_root

    root = resolve_data_root(args.data)
    settings = EvalSettings(dataset=args.dataset, split=args.split, limit=args.episodes, K=4, P=4, R=1)
    if args.temperature is not None:
        settings.temperature = args.temperature
    data = load_eval_data(root, settings)
    if args.backend == "vllm":
        if args.sharing != "on":
            parser.error("--sharing variants are HF backend settings; use --sharing on with --backend vllm")
        backend = make_backend("vllm", model=args.model, adapter=None if args.adapter == "none" else args.adapter,
                               enforce_eager=args.eager)
    else:
        backend = make_backend("hf", model=args.model, adapter=args.adapter, threads=args.threads,
                               autocast=parse_autocast(args.autocast))
        if args.batch_size:
            backend.batch_size = args.batch_size
    variants = {"all": ("on", "call", "off"), "on": ("on",), "call": ("call",), "off": ("off",)}[args.sharing]
    store = getattr(backend, "prefix_store", None)
    suffix = {"on": "", "call": " (within call)", "off": " (no reuse)"}
    modes = args.modes.split(",")
    contexts, expert = reference_contexts(data, make_navigator(backend, settings))
    batches = [contexts[i:i + args.batch] for i in range(0, len(contexts), args.batch)]
    timings: dict[str, list[float]] = {}
    details: dict[str, dict] = {}
    for _ in range(args.rounds):
        for mode in modes:
            for sharing in variants:
                if args.backend == "hf":
                    backend.prefix_sharing = sharing != "off"
                    backend.prefix_store = store if sharing == "on" else None
                backend.clear_prefix_cache()
                settings.selector = mode
                label = mode + suffix[sharing]
                navigator = make_navigator(backend, settings)
                before_calls, before_cached = backend.usage.calls, backend.usage.cached_prompt_tokens
                begin = time.perf_counter()
                letters = [d.letter for batch in batches for d in navigator.decide(batch)]
                timings.setdefault(label, []).append((time.perf_counter() - begin) / len(contexts))
                counts = navigator.counts
                details[label] = {
                    "calls": (backend.usage.calls - before_calls) / len(contexts),
                    "cached": backend.usage.cached_prompt_tokens - before_cached,
                    "verified": counts.get("verified_decisions", 0), "agreed": counts.get("skipped_verification", 0),
                    "accuracy": 100.0 * sum(a == b for a, b in zip(letters, expert)) / len(expert),
                }
    if args.backend == "hf":
        backend.prefix_sharing, backend.prefix_store = True, store
    base_label = modes[0] if "greedy" not in modes else "greedy"
    base = statistics.median(timings[base_label])
    print(f"backend {backend.name} ({getattr(backend, 'numerics', 'numerics unknown')}); {len(contexts)} reference-path decisions from {len(data.episodes)} episodes "
          f"of {args.dataset}/{args.split}; batches of {args.batch}; K=4 P=4 R=1; temperature {settings.temperature}; "
          f"{args.rounds} round(s)")
    print(f"{'mode':<24} {'s/decision':>10} {'vs greedy':>9} {'per round':>17} {'calls/dec':>9} {'verified':>8} "
          f"{'agreed':>7} {'reused tok':>10} {'expert %':>8}")
    for label, values in timings.items():
        per = statistics.median(values)
        d = details[label]
        # each round's ratio against the baseline timed in the same round: load that
        # drifts over minutes moves both, so the spread shows the noise left
        paired = sorted(v / b for v, b in zip(values, timings[base_label]))
        spread = f"{paired[0]:.2f}-{paired[-1]:.2f}x" if len(paired) > 1 else ""
        print(f"{label:<24} {per:>10.3f} {per / base:>8.2f}x {spread:>17} {d['calls']:>9.2f} {d['verified']:>8} "
              f"{d['agreed']:>7} {d['cached']:>10} {d['accuracy']:>8.1f}")
    if args.episodes_mode:
        print("\nwhole episodes (trajectories differ by mode):")
        with tempfile.TemporaryDirectory() as tmp:
            rows = {}
            for mode in modes:
                settings.selector = mode
                begin = time.perf_counter()
                metrics = run_one(backend, data, settings, Path(tmp) / mode)
                decisions = metrics["navigator_counts"].get("decisions", 0)
                rows[mode] = ((time.perf_counter() - begin) / max(decisions, 1), decisions, metrics["SR"])
        first = rows.get("greedy", next(iter(rows.values())))[0]
        for mode, (per, decisions, sr) in rows.items():
            print(f"{mode:<24} {per:>10.3f} {per / first:>8.2f}x {decisions:>9} decisions  SR {sr:.1f}")


if __name__ == "__main__":
    main()
