"""Prefill and generation throughput of the embedded SmolLM2-135M: the optimized
HFBackend paths against a naive fp32 loop, measured in the same process.

    .venv/bin/python benchmarks/bench_inference.py [--prompts 16] [--new-tokens 32]

Naive prefill: one prompt at a time, fp32, logits for every position.
Naive generation: one prompt at a time, fp32, the whole sequence re-run for each
new token (no KV cache); a second reference is transformers' own
``model.generate`` (fp32, KV cache, one prompt at a time).
Optimized: HFBackend (batches, KV cache, last-position logits, bf16 autocast or
bf16 weights). Prompts are synthetic navigation prompts of about 370 tokens, the
size the design notes measured for one-shot R2R step prompts.
"""

from __future__ import annotations

import argparse
import random
import time

import torch

from dvvln.llm.hf import HFBackend
from dvvln.llm.numerics import cpu_has_fast_bf16

ROOMS = ["kitchen", "hallway", "bedroom", "bathroom", "living room", "staircase", "office",
         "dining room", "laundry room", "balcony"]
THINGS = ["a wooden table", "a white sofa", "a potted plant", "a large window", "a painting",
          "a glass door", "a red rug", "two chairs", "a bookshelf", "a ceiling lamp"]
DIRECTIONS = ["go forward", "turn left", "turn right", "go back", "go up", "go down"]


def make_prompt(rng: random.Random, target_words: int = 260) -> str:
    """A one-shot navigation prompt in the paper's format (deterministic per rng)."""
    def option_list() -> str:
        options = ["A. stop"]
        for letter in "BCDEF":
            options.append(
                f"{letter}. {rng.choice(DIRECTIONS)} to a {rng.choice(ROOMS)} with "
                f"{rng.choice(THINGS)} and {rng.choice(THINGS)}"
            )
        return "[" + ", ".join(options) + "]"

    parts = [
        "You are navigating a house. Choose the next action.",
        f"Input: Instruction: Walk past the {rng.choice(ROOMS)} and stop near {rng.choice(THINGS)}. "
        f"Observation: {option_list()} History: Step 1. go forward to a {rng.choice(ROOMS)}.",
        "Output: Prediction: kitchen. View match: C supports the prediction. Action: C.",
    ]
    words = sum(len(p.split()) for p in parts)
    history = []
    while words < target_words:
        step = f"Step {len(history) + 2}. {rng.choice(DIRECTIONS)} to a {rng.choice(ROOMS)} with {rng.choice(THINGS)}."
        history.append(step)
        words += len(step.split())
    parts.append(
        f"Input: Instruction: Go through the {rng.choice(ROOMS)}, pass {rng.choice(THINGS)} and wait "
        f"at the {rng.choice(ROOMS)}. Observation: {option_list()} History: {' '.join(history)}"
    )
    parts.append("Output: Prediction:")
    return "\n".join(parts)


@torch.inference_mode()
def naive_prefill(model, tokenizer, prompts) -> int:
    tokens = 0
    for prompt in prompts:
        ids = tokenizer(prompt, return_tensors="pt")["input_ids"]
        model(input_ids=ids, use_cache=False).logits
        tokens += ids.shape[1]
    return tokens


@torch.inference_mode()
def naive_generate(model, tokenizer, prompts, new_tokens: int) -> int:
    generated = 0
    for prompt in prompts:
        ids = tokenizer(prompt, return_tensors="pt")["input_ids"]
        for _ in range(new_tokens):
            logits = model(input_ids=ids, use_cache=False).logits[:, -1, :]
            ids = torch.cat([ids, logits.argmax(-1, keepdim=True)], dim=1)
            generated += 1
    return generated


@torch.inference_mode()
def hf_generate_reference(model, tokenizer, prompts, new_tokens: int) -> int:
    generated = 0
    for prompt in prompts:
        inputs = tokenizer(prompt, return_tensors="pt")
        out = model.generate(**inputs, max_new_tokens=new_tokens, min_new_tokens=new_tokens,
                             do_sample=False, pad_token_id=tokenizer.pad_token_id)
        generated += out.shape[1] - inputs["input_ids"].shape[1]
    return generated


def backend_prefill(backend: HFBackend, prompts) -> int:
    """Prefill only: the backend's batched forward with last-position logits."""
    encoded = [backend.encode(p) for p in prompts]
    for chunk in backend._chunks([len(e) for e in encoded], 1):
        ids, mask, positions = backend._left_pad([encoded[i] for i in chunk])
        with torch.inference_mode():
            backend._forward(ids, mask, positions, None, logits_to_keep=1)
    return sum(len(e) for e in encoded)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--prompts", type=int, default=8, help="prompts for prefill, generation and scoring")
    parser.add_argument("--naive-gen-prompts", type=int, default=1, help="prompts for the naive generation loops")
    parser.add_argument("--new-tokens", type=int, default=32)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=2,
                        help="interleaved repetitions; the best time of each path is kept (filters CPU contention)")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    rng = random.Random(0)
    prompts = [make_prompt(rng) for _ in range(args.prompts)]
    fp32 = HFBackend("embedded", device="cpu", dtype="fp32", autocast=False, batch_size=args.batch_size)
    model, tokenizer = fp32.model, fp32.tokenizer
    autocast = HFBackend.from_model(model, tokenizer, batch_size=args.batch_size, autocast=True)
    bf16 = HFBackend("embedded", device="cpu", dtype="bf16", autocast=False, batch_size=args.batch_size)
    lengths = [len(fp32.encode(p)) for p in prompts]
    prompt_tokens = sum(lengths)
    naive_prompts = prompts[: args.naive_gen_prompts]
    new = args.new_tokens
    batch = len(prompts)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, native bf16: {cpu_has_fast_bf16()}, "
          f"load average {open('/proc/loadavg').read().split()[0]}")
    print(f"prompts: {batch}, tokens mean {prompt_tokens / batch:.0f} (min {min(lengths)}, max {max(lengths)}), "
          f"batch size {args.batch_size}, new tokens {new}, rounds {args.rounds}")

    def generate_with(backend, n=1, count=batch, temperature=0.0, length=new):
        def run() -> int:
            backend.generate(prompts[:count], n=n, max_new_tokens=length, temperature=temperature, seed=0)
            return backend.last_usage.generated_tokens
        return run

    def score_with(backend):
        continuation = " kitchen. View match: C supports the prediction. Action: C."
        def run() -> int:
            backend.score(prompts, [continuation] * batch)
            return backend.last_usage.prompt_tokens + backend.last_usage.scored_tokens
        return run

    paths = {
        "prefill naive": lambda: naive_prefill(model, tokenizer, prompts),
        "prefill fp32": lambda: backend_prefill(fp32, prompts),
        "prefill autocast": lambda: backend_prefill(autocast, prompts),
        "prefill bf16": lambda: backend_prefill(bf16, prompts),
        "gen naive": lambda: naive_generate(model, tokenizer, naive_prompts, new),
        "gen hf": lambda: hf_generate_reference(model, tokenizer, naive_prompts, new),
        "gen fp32": generate_with(fp32),
        "gen autocast": generate_with(autocast),
        "gen bf16": generate_with(bf16),
        "gen1 fp32": generate_with(fp32, length=1),
        "gen1 autocast": generate_with(autocast, length=1),
        "gen1 bf16": generate_with(bf16, length=1),
        "sample autocast": generate_with(autocast, n=4, count=2, temperature=0.7),
        "sample bf16": generate_with(bf16, n=4, count=2, temperature=0.7),
        "score fp32": score_with(fp32),
        "score autocast": score_with(autocast),
        "score bf16": score_with(bf16),
    }
    # Warm-up: first calls allocate memory and pick kernels.
    naive_prefill(model, tokenizer, prompts[:1])
    for backend in (fp32, autocast, bf16):
        backend.generate(prompts[:2], max_new_tokens=2)
    best: dict[str, float] = {}
    tokens: dict[str, int] = {}
    for _ in range(args.rounds):
        for name, fn in paths.items():
            started = time.perf_counter()
            tokens[name] = fn()
            elapsed = time.perf_counter() - started
            best[name] = min(best.get(name, float("inf")), elapsed)

    def rate(name: str) -> float:
        return tokens[name] / best[name] if best[name] > 0 else float("nan")

    rows = [
        ("prefill", "naive: fp32, one prompt at a time, logits at every position", rate("prefill naive"), "prefill naive"),
        ("prefill", f"backend fp32, batch {args.batch_size}, last-position logits", rate("prefill fp32"), "prefill naive"),
        ("prefill", f"backend fp32 weights + bf16 autocast, batch {args.batch_size}", rate("prefill autocast"), "prefill naive"),
        ("prefill", f"backend bf16 weights, batch {args.batch_size}", rate("prefill bf16"), "prefill naive"),
        ("generate", "naive: fp32, one prompt, whole sequence re-run per token", rate("gen naive"), "gen naive"),
        ("generate", "transformers generate: fp32, one prompt, KV cache", rate("gen hf"), "gen naive"),
    ]
    for key, label in (("fp32", "fp32"), ("autocast", "fp32 + bf16 autocast"), ("bf16", "bf16 weights")):
        rows.append(("generate", f"backend {label}, {batch} prompts, KV cache (incl. prefill)", rate(f"gen {key}"), "gen naive"))
        # decode = (generate N tokens) - (generate 1 token): the prefill and first token cancel.
        tokens[f"decode {key}"] = tokens[f"gen {key}"] - tokens[f"gen1 {key}"]
        best[f"decode {key}"] = best[f"gen {key}"] - best[f"gen1 {key}"]
        rows.append(("decode", f"backend {label}, {batch} rows (time of {new} - time of 1 token)",
                     rate(f"decode {key}"), "gen naive"))
    rows.append(("generate", "backend autocast, 2 prompts x n=4 (shared prefill)", rate("sample autocast"), "gen naive"))
    rows.append(("generate", "backend bf16 weights, 2 prompts x n=4 (shared prefill)", rate("sample bf16"), "gen naive"))
    for key, label in (("fp32", "fp32"), ("autocast", "fp32 + bf16 autocast"), ("bf16", "bf16 weights")):
        rows.append(("score", f"backend {label}, {batch} pairs (tokens read/s)", rate(f"score {key}"), "prefill naive"))

    print(f"\n{'phase':9s} {'path':66s} {'tokens/s':>9s} {'x naive':>8s} {'x fp32 backend':>15s}")
    for phase, label, value, baseline in rows:
        same_phase_fp32 = {"prefill": "prefill fp32", "generate": "gen fp32", "decode": "decode fp32",
                           "score": "score fp32"}[phase]
        print(f"{phase:9s} {label:66s} {value:9.1f} {value / rate(baseline):8.2f} "
              f"{value / rate(same_phase_fp32):15.2f}")
    print("x naive: prefill/score rows against the naive prefill; generate/decode rows against the "
          "naive no-cache loop. x fp32 backend: against the same phase with fp32 weights, no autocast.")


if __name__ == "__main__":
    main()
