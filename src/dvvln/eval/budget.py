"""A run's token and cost budget, and the cost totals metrics.json reports.

The budget counts what a run folder's episodes paid: the prompt and completion
tokens recorded in each finished episode's ``cost`` in ``results.jsonl`` (answers
from the request cache cost nothing, so they add nothing), priced at ``price_in``
and ``price_out`` USD per million tokens. A resumed run counts the episodes already
in the file.

The stop is predicted, at episode boundaries: before a lock-step group starts, the
runner asks :meth:`Budget.fit` how many of its episodes fit in what is left, at the
mean cost per episode of the finished ones; it runs that many and stops (raising
:class:`BudgetReached`) when fewer than the whole group fit. The first group of a
fresh run has nothing to predict from and runs whole, so a run can pass the budget
by at most that group (``--batch-episodes`` sets its size).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Mapping, Optional

MILLION = 1_000_000
#: the EvalSettings fields of a budget, with their command-line flags
FLAGS = {"max_tokens_total": "--max-tokens-total", "price_in": "--price-in", "price_out": "--price-out",
         "max_cost": "--max-cost"}


class BudgetReached(Exception):
    """A run stopped at an episode boundary before passing its budget; the message is
    the one line a command prints."""


@dataclass
class Spent:
    """What finished episodes paid: their count and tokens."""

    episodes: int = 0
    prompt_tokens: float = 0.0
    generated_tokens: float = 0.0

    @property
    def tokens(self) -> float:
        return self.prompt_tokens + self.generated_tokens

    def add(self, record: Mapping) -> None:
        cost = record.get("cost")
        if not isinstance(cost, Mapping):
            return
        self.episodes += 1
        self.prompt_tokens += float(cost.get("prompt_tokens", 0.0))
        self.generated_tokens += float(cost.get("generated_tokens", 0.0))

    @classmethod
    def of(cls, records: Iterable[Mapping]) -> "Spent":
        spent = cls()
        for record in records:
            spent.add(record)
        return spent


@dataclass(frozen=True)
class Budget:
    """``max_tokens_total`` (prompt + completion tokens), ``max_cost`` (USD at the
    prices); None: no limit."""

    max_tokens_total: Optional[int] = None
    price_in: Optional[float] = None
    price_out: Optional[float] = None
    max_cost: Optional[float] = None

    def __post_init__(self) -> None:
        check_budget(self.max_tokens_total, self.price_in, self.price_out, self.max_cost)

    @classmethod
    def of(cls, values: Optional[Mapping]) -> "Budget":
        """From a mapping holding the fields (an EvalSettings' ``as_dict()``; others ignored)."""
        values = values or {}
        return cls(**{name: values.get(name) for name in FLAGS})

    @property
    def limited(self) -> bool:
        return self.max_tokens_total is not None or self.max_cost is not None

    @property
    def priced(self) -> bool:
        return self.price_in is not None or self.price_out is not None

    def usd(self, prompt_tokens: float, generated_tokens: float) -> float:
        return ((self.price_in or 0.0) * prompt_tokens + (self.price_out or 0.0) * generated_tokens) / MILLION

    def _limits(self, spent: Spent, sample: Optional[Spent] = None) -> list[tuple[str, float, float, float]]:
        """(what, limit, used by ``spent``, mean per episode of ``sample``, default
        ``spent``) for each limit set."""
        sample = spent if sample is None else sample
        per = max(sample.episodes, 1)
        out = []
        if self.max_tokens_total is not None:
            out.append(("tokens", float(self.max_tokens_total), spent.tokens, sample.tokens / per))
        if self.max_cost is not None:
            out.append(("USD", self.max_cost, self.usd(spent.prompt_tokens, spent.generated_tokens),
                        self.usd(sample.prompt_tokens, sample.generated_tokens) / per))
        return out

    def fit(self, spent: Spent, wanted: int, sample: Optional[Spent] = None) -> int:
        """How many of ``wanted`` more episodes to start after ``spent``: all without a
        limit or without a finished episode to predict from; else as many as the mean
        per episode (of ``sample``, default the finished ones) leaves room for (0 once
        a limit is reached)."""
        sample = spent if sample is None else sample
        take = wanted
        for _, limit, used, mean in self._limits(spent, sample):
            if used >= limit:
                return 0
            if sample.episodes and mean > 0:
                take = min(take, math.floor((limit - used) / mean))
        return max(take, 0)

    def reached_message(self, spent: Spent, saved: int, total: int, where: object) -> str:
        """The one line a stopped run prints."""
        parts = []
        for what, limit, used, mean in self._limits(spent):
            if what == "USD":
                parts.append(f"spent ${used:.4f} of --max-cost ${limit:g} (${mean:.4f} per episode)")
            else:
                parts.append(f"spent {used:.0f} of --max-tokens-total {limit:.0f} tokens ({mean:.0f} per episode)")
        return (f"budget reached: {saved} of {total} episodes saved in {where}; {'; '.join(parts)}; "
                "the next episode would pass it: raise the limit and run the same command again to continue")


def check_budget(max_tokens_total, price_in, price_out, max_cost) -> None:
    """ValueError naming the flag for a budget that cannot work."""
    if max_tokens_total is not None and max_tokens_total < 1:
        raise ValueError(f"--max-tokens-total must be >= 1, got {max_tokens_total}")
    for flag, value in (("--price-in", price_in), ("--price-out", price_out), ("--max-cost", max_cost)):
        if value is not None and (not math.isfinite(value) or value < 0):
            raise ValueError(f"{flag} must be a number >= 0, got {value}")
    if max_cost is not None and not (price_in or price_out):
        raise ValueError("--max-cost needs a price: --price-in and/or --price-out (USD per million tokens)")


def cost_totals(records: list[Mapping], keys: Iterable[str], budget: Budget) -> dict:
    """metrics.json's ``cost_total`` (sums over the episodes' recorded costs),
    ``cost_per_episode`` (their means) and, with a price, ``cost_usd``."""
    costed = [r for r in records if isinstance(r.get("cost"), Mapping)]
    if not costed:
        return {}
    keys = list(keys)
    total = {key: sum(float(r["cost"].get(key, 0.0)) for r in costed) for key in keys}
    out = {"cost_total": {"episodes": len(costed), **{k: round(v, 3) for k, v in total.items()}},
           "cost_per_episode": {k: round(v / len(costed), 3) for k, v in total.items()}}
    if budget.priced:
        usd = budget.usd(total.get("prompt_tokens", 0.0), total.get("generated_tokens", 0.0))
        decisions = sum(int(r.get("decisions", 0)) for r in costed)
        out["cost_usd"] = {"price_in": budget.price_in, "price_out": budget.price_out, "total": round(usd, 6),
                           "per_episode": round(usd / len(costed), 6),
                           "per_decision": round(usd / decisions, 8) if decisions else None}
    return out
