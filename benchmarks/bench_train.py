"""Training throughput of bias tuning on the embedded SmolLM2-135M: the optimized loop
against a naive fp32 loop, measured in the same process on the same examples.

    .venv/bin/python benchmarks/bench_train.py [--examples 48] [--episodes 40] [--ablate]
    .venv/bin/python benchmarks/bench_train.py --packing [--steps 24] [--tfv-negatives 3] [--row-tokens 512,0,1024:dense]

Examples are real CoT step records (R2R train via ../shared/data or $DVVLN_DATA, or a
synthetic world passed with --data), built with `dvvln.train.labels`.

Naive: the prompt with the in-context example (as the agent is prompted), shuffled
batches of 8 padded to the longest, fp32, transformers' own loss (LM head over every
position). Optimized: the training prompt without the example, length-bucketed
batches under a token budget, bf16 autocast with fp32 master weights where the CPU
has native bf16 (--autocast auto; on/off force it), LM head on target positions only
(what `dvvln train` does by default). --ablate measures bf16 autocast on its own
whatever the CPU.

Reported: examples/s (supervised steps per second, the throughput that decides how
long a training run takes), tokens/s over real (non-pad) tokens, padding share, peak
resident memory of a step, and ratios optimized / naive. Every lever is also measured
on its own with --ablate. Configurations are run round-robin, one batch each in
turn, so load from other processes on a shared CPU affects all of them alike.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import torch

from dvvln.env.captions import NavGPTCaptions
from dvvln.env.data_root import connectivity_dir, resolve_data_root
from dvvln.env.datasets import load_episodes
from dvvln.env.graph import GraphStore
from dvvln.env.observations import ObservationBuilder
from dvvln.llm import normbias
from dvvln.llm.loading import load_causal_lm
from dvvln.train.data import collate, plan_batches, tokenize_records
from dvvln.train.entities import SpacyEntityExtractor
from dvvln.train.labels import LabelBuilder, LabelConfig
from dvvln.train.loss import autocast_context, model_parts, target_loss_sum
from dvvln.train.matching import LexicalMatcher
from dvvln.train.config import PACKED_ATTENTION, PACKING_ROW_TOKENS, autocast_for
from dvvln.train.packing import collate_rows, mask_kind_for, pack_examples, packed_loss_sum


def build_records(root: Path, episodes: int, in_context_example: bool, **label_options) -> list[dict]:
    chosen = load_episodes(root, "r2r", "train")[:episodes]
    builder = LabelBuilder(
        GraphStore(connectivity_dir(root)), ObservationBuilder(NavGPTCaptions(root, summarized=True)),
        SpacyEntityExtractor(), LexicalMatcher(),
        LabelConfig(tasks=("cot",), in_context_example=in_context_example, **label_options),
    )
    return list(builder.records(chosen))


class Config:
    """One training configuration: its batches, optimizer and running totals."""

    def __init__(self, name, model, tokenizer, records, *, batching, autocast, target_head, examples,
                 batch_size, batch_tokens):
        self.name, self.model, self.autocast, self.target_head = name, model, autocast, target_head
        chosen, _ = tokenize_records(records[:examples], tokenizer, max_length=2048)
        lengths = [len(e) for e in chosen]
        plan = plan_batches(lengths, seed=0, epoch=0, batching=batching, batch_size=batch_size,
                            batch_tokens=max(batch_tokens, max(lengths)), max_batch_size=64)
        self.batches = [collate([chosen[i] for i in b], tokenizer.pad_token_id) for b in plan]
        self.examples, self.mean_len = len(chosen), sum(lengths) / len(lengths)
        self.layout = f"{len(chosen)} records"  # what one unit of its batches is
        self.optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-5)
        self.seconds = 0.0
        self.real = self.padded = 0
        self.peak_gib = 0.0
        self.done = 0

    def step(self, batch, timed: bool = True) -> None:
        _reset_peak()
        started = time.perf_counter()
        self.optimizer.zero_grad(set_to_none=True)
        if self.target_head:
            loss, count = target_loss_sum(self.model, batch, "bf16" if self.autocast else "none")
            (loss / count).backward()
        else:
            context = torch.autocast("cpu", dtype=torch.bfloat16) if self.autocast else torch.autocast("cpu", enabled=False)
            with context:
                loss = self.model(**batch).loss
            loss.float().backward()
        self.optimizer.step()
        if timed:
            self.seconds += time.perf_counter() - started
            self.real += int(batch["attention_mask"].sum())
            self.padded += batch["input_ids"].numel()
            self.done += 1
        self.peak_gib = max(self.peak_gib, _peak_gib())

    def result(self) -> dict:
        return {
            "examples_s": self.examples / self.seconds, "tok_s": self.real / self.seconds,
            "padding": 1 - self.real / self.padded, "seconds": self.seconds, "batches": len(self.batches),
            "mean_batch": self.examples / len(self.batches), "mean_len": self.mean_len, "peak_gib": self.peak_gib,
        }


def _reset_peak() -> None:
    """Reset the kernel's peak-RSS counter so each step's peak is its own."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass


def _peak_gib() -> float:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / (1 << 20)
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / (1 << 20)


def measure(configs: list[Config]) -> None:
    """One untimed warm-up step each, then round-robin over the configurations so a
    change in machine load (the CPU is shared) hits all of them alike."""
    for config in configs:
        config.step(config.batches[0], timed=False)
    while any(c.done < len(c.batches) for c in configs):
        for config in configs:
            if config.done < len(config.batches):
                config.step(config.batches[config.done])


class PackedConfig(Config):
    """The same records as shared-prefix rows (train.packing), batched under the same token budget."""

    def __init__(self, name, model, tokenizer, records, *, autocast, batch_tokens, row_tokens, attention,
                 share: bool = True):
        self.name, self.model, self.autocast, self.target_head = name, model, autocast, True
        chosen, _ = tokenize_records(records, tokenizer, max_length=2048)
        # share=False: every record a one-node row of its own (nothing shared), to tell the
        # attention function's part from the sharing's
        rows = pack_examples(records, chosen, row_tokens=row_tokens, **({} if share else {"min_shared": 1 << 30}))
        lengths = [len(r) for r in rows]
        plan = plan_batches(lengths, seed=0, epoch=0, batching="bucket", batch_tokens=max(batch_tokens, max(lengths)),
                            max_batch_size=64)
        kind = mask_kind_for(model)
        self.batches = [dict(collate_rows([rows[i] for i in b], tokenizer.pad_token_id, attention, kind),
                             real_tokens=sum(lengths[i] for i in b)) for b in plan]
        self.examples, self.mean_len = len(chosen), sum(lengths) / len(lengths)
        self.layout = f"{len(rows)} rows"
        self.optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-5)
        self.seconds = 0.0
        self.real = self.padded = 0
        self.peak_gib = 0.0
        self.done = 0
        self._parts = model_parts(model)

    def step(self, batch, timed: bool = True) -> None:
        _reset_peak()
        started = time.perf_counter()
        self.optimizer.zero_grad(set_to_none=True)
        decoder, head = self._parts
        loss, count = packed_loss_sum(self.model, batch, decoder, head, autocast_context("bf16" if self.autocast else "none"))
        (loss / count).backward()
        self.optimizer.step()
        if timed:
            self.seconds += time.perf_counter() - started
            self.real += int(batch["real_tokens"])
            self.padded += batch["input_ids"].numel()
            self.done += 1
        self.peak_gib = max(self.peak_gib, _peak_gib())


def _autocast(args) -> bool:
    """--autocast as a flag; auto is dvvln train's own choice on this CPU."""
    return autocast_for("cpu") == "bf16" if args.autocast == "auto" else args.autocast == "on"


def packing_main(args, root: Path) -> int:
    """The current loop against the packed one on the same real R2R steps' records: per
    step its CoT record, its TFV records (True, and --tfv-negatives False ones) and its
    MEV record, the shape of a verifier-led training mix."""
    records = build_records(root, args.episodes, in_context_example=False, verifier=True,
                            tfv_negatives=args.tfv_negatives)
    steps = sorted({(r["episode_id"], r["step"]) for r in records})[: args.steps]
    wanted = set(steps)
    records = [r for r in records if (r["episode_id"], r["step"]) in wanted]
    autocast = _autocast(args)
    model, tokenizer = load_causal_lm("embedded", dtype="fp32")
    normbias.apply(model)
    normbias.trainable(model)
    model.train()
    tasks = {t: sum(r["task"] == t for r in records) for t in ("cot", "tfv", "mev")}
    print(f"SmolLM2-135M bias tuning, {torch.get_num_threads()} threads, bf16 autocast {'on' if autocast else 'off'}; "
          f"{len(steps)} real R2R train steps, {len(records)} records ({tasks})")
    unpacked = Config("unpacked: bucketed, target head", model, tokenizer, records, batching="bucket",
                      autocast=autocast, target_head=True, examples=len(records), batch_size=8,
                      batch_tokens=args.batch_tokens)
    caps = []  # (row cap, attention) per packed configuration
    for entry in args.row_tokens.split(","):
        cap, _, attention = entry.partition(":")
        if (attention or args.attention) not in PACKED_ATTENTION:
            raise SystemExit(f"--row-tokens {entry}: attention must be one of {', '.join(PACKED_ATTENTION)}")
        caps.append((int(cap), attention or args.attention))
    packed = [PackedConfig(f"packed: rows <= {cap}, {attention}", model, tokenizer, records, autocast=autocast,
                           batch_tokens=args.batch_tokens, row_tokens=cap, attention=attention)
              for cap, attention in caps]
    alone = PackedConfig(f"records alone, {caps[0][1]}", model, tokenizer, records, autocast=autocast,
                         batch_tokens=args.batch_tokens, row_tokens=caps[0][0], attention=caps[0][1], share=False)
    measure([unpacked, *packed, alone])
    for config in (unpacked, *packed, alone):
        r = config.result()
        print(f"{config.name:32s} {r['examples_s']:6.2f} records/s {r['tok_s']:6.0f} tok/s  {r['batches']} batches, "
              f"{config.layout}, mean row {r['mean_len']:.0f} tok  {r['seconds']:6.1f} s  peak {r['peak_gib']:.1f} GiB")
    baseline = unpacked.result()["examples_s"]
    for (cap, attention), config in list(zip(caps, packed))[1:]:
        print(f"rows <= {cap} tokens, {attention} attention: packed/unpacked records per second: "
              f"{config.result()['examples_s'] / baseline:.2f}")
    print(f"the attention alone (every record its own row, {caps[0][1]} attention): records per second "
          f"{alone.result()['examples_s'] / baseline:.2f}x the unpacked loop; the sharing: packed "
          f"{packed[0].result()['examples_s'] / alone.result()['examples_s']:.2f}x that")
    print(f"packed/unpacked records per second: {packed[0].result()['examples_s'] / baseline:.2f}")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=None, help="data root (default: $DVVLN_DATA or ../shared/data)")
    parser.add_argument("--episodes", type=int, default=40, help="R2R train episodes to label")
    parser.add_argument("--examples", type=int, default=48, help="step examples trained on per configuration")
    parser.add_argument("--batch-size", type=int, default=6, help="naive batch size (8 needs about 10 GiB)")
    parser.add_argument("--batch-tokens", type=int, default=3072, help="optimized padded-token budget per batch")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--ablate", action="store_true", help="also measure each lever on its own")
    parser.add_argument("--packing", action="store_true",
                        help="instead: the current loop against shared-prefix packing on the same records")
    parser.add_argument("--steps", type=int, default=24, help="--packing: R2R steps whose records are trained on")
    parser.add_argument("--tfv-negatives", type=int, default=3, help="--packing: TFV False records per step")
    parser.add_argument("--row-tokens", default=str(PACKING_ROW_TOKENS),
                        help="--packing: longest packed row, or a comma list of them measured side by side "
                             "(the last line is the first's ratio)")
    parser.add_argument("--attention", choices=PACKED_ATTENTION, default=PACKED_ATTENTION[0],
                        help="--packing: attention of the packed rows where --row-tokens names none (CAP:ATTENTION)")
    parser.add_argument("--autocast", choices=("auto", "on", "off"), default="auto",
                        help="bf16 autocast of the optimized and packed loops (auto: where the CPU has native bf16)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    root = resolve_data_root(args.data)
    if args.packing:
        return packing_main(args, root)
    long_records = build_records(root, args.episodes, in_context_example=True)
    short_records = build_records(root, args.episodes, in_context_example=False)
    if len(short_records) < args.examples:
        print(f"only {len(short_records)} step records from {args.episodes} episodes; raise --episodes", file=sys.stderr)
        return 2
    model, tokenizer = load_causal_lm("embedded", dtype="fp32")
    normbias.apply(model)
    trainable = normbias.trainable(model)
    model.train()
    print(f"SmolLM2-135M bias tuning, {trainable:,} trainable parameters, {torch.get_num_threads()} threads, "
          f"{args.examples} examples per configuration")
    common = dict(examples=args.examples, batch_size=args.batch_size, batch_tokens=args.batch_tokens)
    naive = dict(batching="random", autocast=False, target_head=False)
    autocast = _autocast(args)
    best = dict(batching="bucket", autocast=autocast, target_head=True)
    specs = [("naive: fp32, example prompts, batch %d, full LM head" % args.batch_size, long_records, naive)]
    if args.ablate:
        specs += [
            ("  naive + bf16 autocast", long_records, {**naive, "autocast": True}),
            ("  naive + length bucketing", long_records, {**naive, "batching": "bucket"}),
            ("  naive + target-only LM head", long_records, {**naive, "target_head": True}),
            ("  naive + short prompts", short_records, naive),
            ("  optimized but example prompts", long_records, best),
        ]
    specs.append((f"optimized: {'bf16' if autocast else 'fp32'}, short prompts, bucketed, target head", short_records,
                  best))
    configs = [Config(name, model, tokenizer, records, **options, **common) for name, records, options in specs]
    measure(configs)
    results = [(c.name, c.result()) for c in configs]
    for name, r in results:
        print(f"{name:56s} {r['examples_s']:6.2f} ex/s {r['tok_s']:6.0f} tok/s  padding {100 * r['padding']:4.1f}%  "
              f"{r['batches']} batches of {r['mean_batch']:.1f} x {r['mean_len']:.0f} tok  {r['seconds']:6.1f} s  "
              f"peak {r['peak_gib']:.1f} GiB")
    base, top = results[0][1], results[-1][1]
    for name, r in results[1:]:
        print(f"ratio {name.strip()} / naive: {r['examples_s'] / base['examples_s']:.2f}x examples/s, "
              f"{r['tok_s'] / base['tok_s']:.2f}x tokens/s")
    print(f"RATIO optimized/naive: {top['examples_s'] / base['examples_s']:.2f}x examples/s, "
          f"{top['tok_s'] / base['tok_s']:.2f}x tokens/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
