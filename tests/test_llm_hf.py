"""HFBackend on a tiny random Llama: sampling, batching, stop strings, scoring."""

from __future__ import annotations

import pytest
import torch

from dvvln.llm.base import LLMBackend
from dvvln.llm.hf import HFBackend
from dvvln.llm.util import common_prefix_length

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

PROMPTS = [
    "Walk past the kitchen and stop at the bottom of the stairs.",
    "Action:",
    "Is this the correct next step? Answer True or False. Answer:",
    "Go",
]


@pytest.fixture(scope="module")
def tiny_dir(tiny_llama):
    return tiny_llama  # tests/conftest.py


@pytest.fixture(scope="module")
def backend(tiny_dir):
    return HFBackend(tiny_dir, device="cpu", dtype="fp32", autocast=False, batch_size=4)


def manual_logprob(model, tokenizer, prompt: str, continuation: str) -> float:
    """Reference: one unpadded forward pass over prompt+continuation."""
    prompt_ids = tokenizer(prompt)["input_ids"]
    full_ids = tokenizer(prompt + continuation)["input_ids"]
    split = common_prefix_length(prompt_ids, full_ids)
    with torch.no_grad():
        logits = model(input_ids=torch.tensor([full_ids])).logits[0].double()
    logprobs = torch.log_softmax(logits, dim=-1)
    return float(sum(logprobs[t - 1, full_ids[t]] for t in range(split, len(full_ids))))


def test_implements_protocol(backend):
    assert isinstance(backend, LLMBackend)


def test_greedy_batched_equals_unbatched(backend):
    batched = backend.generate(PROMPTS, max_new_tokens=12)
    single = [backend.generate([p], max_new_tokens=12)[0] for p in PROMPTS]
    assert batched == single
    assert all(len(row) == 1 and row[0] for row in batched)


def test_greedy_n_copies(backend):
    out = backend.generate(PROMPTS[:2], n=3, max_new_tokens=6)
    assert [len(row) for row in out] == [3, 3]
    assert all(len(set(row)) == 1 for row in out)


def test_sampling_reproducible_and_batch_independent(backend):
    first = backend.generate(PROMPTS, n=3, temperature=1.0, max_new_tokens=8, seed=7)
    again = backend.generate(PROMPTS, n=3, temperature=1.0, max_new_tokens=8, seed=7)
    assert first == again
    assert [len(row) for row in first] == [3] * len(PROMPTS)
    reversed_batch = backend.generate(PROMPTS[::-1], n=3, temperature=1.0, max_new_tokens=8, seed=7)
    assert reversed_batch[::-1] == first
    alone = backend.generate([PROMPTS[2]], n=3, temperature=1.0, max_new_tokens=8, seed=7)
    assert alone[0] == first[2]
    other_seed = backend.generate(PROMPTS, n=3, temperature=1.0, max_new_tokens=8, seed=8)
    assert other_seed != first
    # samples of one prompt differ from each other (independent streams)
    assert any(len(set(row)) > 1 for row in first)


def test_top_p_tiny_keeps_only_the_most_likely_token(backend):
    greedy = backend.generate(PROMPTS, max_new_tokens=6)
    nucleus = backend.generate(PROMPTS, n=2, temperature=1.0, top_p=1e-6, max_new_tokens=6, seed=3)
    assert nucleus == [row * 2 for row in greedy]


def test_stop_strings_cut_and_stop_early(backend):
    full = backend.generate([PROMPTS[0]], max_new_tokens=16)[0][0]
    assert len(full) > 6
    stop = full[4:6]
    cut = backend.generate([PROMPTS[0]], max_new_tokens=16, stop=[stop])[0][0]
    assert cut == full[: full.find(stop)]
    assert stop not in cut
    assert backend.last_usage.generated_tokens < 16


def test_max_new_tokens_zero_and_validation(backend):
    assert backend.generate(PROMPTS[:2], n=2, max_new_tokens=0) == [["", ""], ["", ""]]
    with pytest.raises(ValueError, match="n must be"):
        backend.generate(PROMPTS, n=0)
    with pytest.raises(ValueError, match="top_p"):
        backend.generate(PROMPTS, top_p=0.0)
    with pytest.raises(TypeError):
        backend.generate("one string")


def test_score_matches_manual_computation(backend):
    continuations = [" the stairs", " C.", " True", "ward to the door"]
    got = backend.score(PROMPTS, continuations)
    for prompt, continuation, value in zip(PROMPTS, continuations, got):
        expected = manual_logprob(backend.model, backend.tokenizer, prompt, continuation)
        assert value == pytest.approx(expected, abs=1e-4)
    assert backend.score(["Go"], [""]) == [0.0]


def test_score_tokenization_boundary(backend):
    # The prompt ends in a space that merges with the continuation's first word.
    prompt, continuation = "Answer: ", "True"
    ids_prompt = backend.tokenizer(prompt)["input_ids"]
    ids_full = backend.tokenizer(prompt + continuation)["input_ids"]
    assert ids_full[: len(ids_prompt)] != ids_prompt
    value = backend.score([prompt], [continuation])[0]
    assert value == pytest.approx(manual_logprob(backend.model, backend.tokenizer, prompt, continuation), abs=1e-4)


def test_score_batch_independent(backend):
    alone = backend.score([PROMPTS[0]], [" the stairs"])[0]
    mixed = backend.score([PROMPTS[3], PROMPTS[0], PROMPTS[1]], [" forward", " the stairs", " B"])[1]
    assert mixed == pytest.approx(alone, abs=1e-4)


def test_score_choices_fast_and_slow_paths_agree(backend):
    prompt = PROMPTS[2]
    options = [" True", " False"]
    probs = backend.score_choices(prompt, options)
    assert sum(probs) == pytest.approx(1.0)
    logps = backend.score([prompt, prompt], options)
    expected = torch.softmax(torch.tensor(logps, dtype=torch.float64), 0).tolist()
    assert probs == pytest.approx(expected, abs=1e-4)
    multi = backend.score_choices(prompt, [" True story", " False"])  # multi-token: slow path
    logps = backend.score([prompt, prompt], [" True story", " False"])
    assert multi == pytest.approx(torch.softmax(torch.tensor(logps, dtype=torch.float64), 0).tolist(), abs=1e-6)


def test_usage_accounting(backend):
    before = backend.usage.calls
    backend.generate(PROMPTS[:2], n=2, temperature=1.0, max_new_tokens=5, seed=1)
    usage = backend.last_usage
    assert usage.calls == 1 and usage.prompts == 2
    assert usage.prompt_tokens == sum(len(backend.encode(p)) for p in PROMPTS[:2])
    assert 2 <= usage.generated_tokens <= 2 * 2 * 5
    backend.score(PROMPTS[:1], [" the stairs"])
    assert backend.last_usage.scored_tokens >= 2
    assert backend.usage.calls == before + 2


def test_small_batch_size_and_token_budget_give_same_results(tiny_dir, backend):
    small = HFBackend(tiny_dir, device="cpu", dtype="fp32", autocast=False, batch_size=1, max_batch_tokens=8)
    assert small.generate(PROMPTS, n=2, temperature=0.9, max_new_tokens=6, seed=5) == backend.generate(
        PROMPTS, n=2, temperature=0.9, max_new_tokens=6, seed=5
    )
    assert small.score(PROMPTS, [" a"] * 4) == pytest.approx(backend.score(PROMPTS, [" a"] * 4), abs=1e-4)


def test_from_model_and_bf16_autocast(backend, tiny_dir):
    wrapped = HFBackend.from_model(backend.model, backend.tokenizer, autocast=True)
    out = wrapped.generate(PROMPTS[:2], max_new_tokens=4)
    assert [len(row) for row in out] == [1, 1]
    approx = wrapped.score(PROMPTS[:1], [" the stairs"])[0]
    exact = backend.score(PROMPTS[:1], [" the stairs"])[0]
    assert approx == pytest.approx(exact, rel=0.1, abs=0.5)
    # the arithmetic each backend's results come from, as runs record it
    from dvvln.llm.numerics import cpu_has_fast_bf16, cpu_kernel_family

    family = cpu_kernel_family()
    assert family.startswith("cpu-") and family.endswith("-bf16") == cpu_has_fast_bf16()
    assert backend.numerics == f"{family}:float32" and backend.info()["numerics"] == backend.numerics
    assert wrapped.numerics == f"{family}:float32+bf16-autocast"
    own = HFBackend(tiny_dir, device="cpu", dtype="fp32", autocast=False)  # the exact head rewires its model
    exact_head = HFBackend.from_model(own.model, own.tokenizer, autocast=True, exact_scores=True)
    assert exact_head.numerics == f"{family}:float32+bf16-autocast+fp32-scores"


def test_prompt_too_long_is_rejected(backend):
    with pytest.raises(ValueError, match="prompt 0"):
        backend.generate(["word " * 3000], max_new_tokens=4)


@pytest.mark.gpu
def test_cuda_matches_cpu(tiny_dir, backend):
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    gpu = HFBackend(tiny_dir, device="cuda", dtype="fp32", autocast=False, batch_size=4)
    assert gpu.info()["device"].startswith("cuda")
    assert gpu.score(PROMPTS, [" a"] * 4) == pytest.approx(backend.score(PROMPTS, [" a"] * 4), abs=1e-3)
    first = gpu.generate(PROMPTS, n=2, temperature=1.0, max_new_tokens=6, seed=1)
    assert first == gpu.generate(PROMPTS, n=2, temperature=1.0, max_new_tokens=6, seed=1)
    bf16 = HFBackend(tiny_dir, device="cuda", dtype="bf16", batch_size=4)
    assert [len(row) for row in bf16.generate(PROMPTS, n=3, temperature=1.0, max_new_tokens=4)] == [3] * 4


def test_sampling_frequencies_follow_the_model(backend):
    """First-token samples match softmax(logits / T): the five most likely first
    tokens appear with their model probability (within 4 standard errors)."""
    from collections import Counter

    prompt, temperature, draws = PROMPTS[1], 0.7, 800
    ids = torch.tensor([backend.encode(prompt)])
    with torch.no_grad():
        probs = torch.softmax(backend.model(input_ids=ids).logits[0, -1].double() / temperature, dim=-1)
    expected = Counter()
    eos = backend.tokenizer.eos_token_id
    for token, p in enumerate(probs.tolist()):
        expected["" if token == eos else backend.tokenizer.decode([token], skip_special_tokens=True)] += p
    texts = backend.generate([prompt], n=draws, temperature=temperature, max_new_tokens=1, seed=0)[0]
    seen = Counter(texts)
    top = sorted(expected, key=expected.get, reverse=True)[:5]
    assert expected[top[0]] > 0.05
    for text in top:
        p = expected[text]
        assert abs(seen[text] / draws - p) < 4 * (p * (1 - p) / draws) ** 0.5 + 1e-3, (text, p, seen[text])


SHARED_HEAD = (
    "Check a navigation decision. Input: Instruction: Walk past the sofa, turn left at the "
    "kitchen and stop by the stairs. Observation: [A. stop, B. go forward to <a sofa>] Candidate:"
)
SHARED_PROMPTS = [SHARED_HEAD + tail for tail in (" B. Answer:", " A. Is it? Answer:", " C, the long one. Answer:")] + [
    "Navigate a house: a different prompt with no shared head at all. Output:",
    "Check a navigation decision. Input: Instruction: Go up the stairs. Answer:",
]


def test_shared_prefix_lengths():
    from dvvln.llm.prefill import shared_prefix_lengths

    rows = [[1, 2, 3, 4, 5], [1, 2, 3, 9], [7, 8], [1, 2, 3, 4, 5, 6], [7, 8, 9]]
    assert shared_prefix_lengths(rows, min_shared=2) == [4, 3, 0, 5, 2]
    # a prompt that is a prefix of another keeps one token of its own; short overlaps are ignored
    assert shared_prefix_lengths(rows, min_shared=3) == [4, 3, 0, 5, 0]
    assert shared_prefix_lengths([[1, 2, 3]], min_shared=1) == [0]


def test_shared_prefix_prefill_gives_the_same_texts_and_probabilities(tiny_dir):
    """Prefilling a shared head once must not change what the model computes."""
    sharing = HFBackend(tiny_dir, device="cpu", dtype="fp32", autocast=False, batch_size=16)
    plain = HFBackend(tiny_dir, device="cpu", dtype="fp32", autocast=False, batch_size=16)
    plain.prefix_sharing = False
    assert sharing.generate(SHARED_PROMPTS, max_new_tokens=10) == plain.generate(SHARED_PROMPTS, max_new_tokens=10)
    assert sharing.last_usage.cached_prompt_tokens > 0
    assert plain.last_usage.cached_prompt_tokens == 0
    kwargs = dict(n=3, temperature=1.0, top_p=0.9, max_new_tokens=6, seed=5)
    assert sharing.generate(SHARED_PROMPTS, **kwargs) == plain.generate(SHARED_PROMPTS, **kwargs)
    choices = [[" True", " False"]] * len(SHARED_PROMPTS)
    shared_probs = sharing.score_choices_batch(SHARED_PROMPTS, choices)
    plain_probs = plain.score_choices_batch(SHARED_PROMPTS, choices)
    assert sum(shared_probs, []) == pytest.approx(sum(plain_probs, []), abs=1e-5)
    continuations = [" go", " True", " up the stairs", " a", " False"]
    assert sharing.score(SHARED_PROMPTS, continuations) == pytest.approx(plain.score(SHARED_PROMPTS, continuations), abs=1e-4)
    assert sharing.last_usage.cached_prompt_tokens > 0
    # one prompt, several multi-token continuations: the head must stop before the scored part
    same = [SHARED_PROMPTS[0]] * 3
    options = [" go up the stairs", " go down", " stop here now"]
    assert sharing.score(same, options) == pytest.approx(plain.score(same, options), abs=1e-4)
    # and the same as each prompt alone
    assert [sharing.generate([p], max_new_tokens=10)[0] for p in SHARED_PROMPTS] == plain.generate(
        SHARED_PROMPTS, max_new_tokens=10)


def test_nucleus_from_the_top_k_equals_the_full_sort(backend, monkeypatch):
    """Top-p sampling looks at the top NUCLEUS_TOP_K first; when they hold less than
    top_p it falls back to sorting the vocabulary: both give the same samples."""
    import dvvln.llm.decoding as hf

    kwargs = dict(n=4, temperature=1.5, top_p=0.9, max_new_tokens=6, seed=3)
    wide = backend.generate(PROMPTS, **kwargs)
    monkeypatch.setattr(hf, "NUCLEUS_TOP_K", 2)  # too few: every step takes the fallback
    assert backend.generate(PROMPTS, **kwargs) == wide


def test_prefix_store_serves_later_calls_with_the_same_results(tiny_dir):
    """A prompt that extends one prefilled in an earlier call starts from the stored
    states -- and computes exactly what a fresh prefill computes."""
    stored = HFBackend(tiny_dir, device="cpu", dtype="fp32", autocast=False, prefix_cache_tokens=4096)
    plain = HFBackend(tiny_dir, device="cpu", dtype="fp32", autocast=False)
    plain.prefix_sharing = False
    head = SHARED_PROMPTS[0]
    assert len(stored.encode(head)) >= 32
    assert stored.generate([head], max_new_tokens=4) == plain.generate([head], max_new_tokens=4)
    assert stored.last_usage.cached_prompt_tokens == 0
    extended = [head + " Candidate: go up the stairs. Answer:", head + " Candidate: stop. Is it? Answer:"]
    for prompt in extended:  # one prompt per call: only the store can share anything
        assert stored.generate([prompt], max_new_tokens=6) == plain.generate([prompt], max_new_tokens=6)
        assert stored.last_usage.cached_prompt_tokens >= 16
    # Sampled, the two agree up to float rounding (~1e-6 in a logit: the stored states were
    # computed at another sequence length). Without a nucleus the draw is an inverse CDF in
    # vocabulary order, which rounding flips only at a boundary; top-p sorts the random
    # model's near-uniform probabilities first, where rounding reorders near-ties.
    kwargs = dict(n=3, temperature=1.0, top_p=1.0, max_new_tokens=6, seed=2)
    assert stored.generate(extended, **kwargs) == plain.generate(extended, **kwargs)
    assert stored.score(extended, [" True", " False"]) == pytest.approx(plain.score(extended, [" True", " False"]), abs=1e-4)
    assert stored.last_usage.cached_prompt_tokens > 0
    choices = [[" True", " False"]] * 2
    assert sum(stored.score_choices_batch(extended, choices), []) == pytest.approx(
        sum(plain.score_choices_batch(extended, choices), []), abs=1e-5)
    assert stored.prefix_store.hits > 0 and stored.prefix_store.tokens <= 4096
    stored.clear_prefix_cache()
    assert stored.prefix_store.tokens == 0
    stored.generate([extended[0]], max_new_tokens=2)
    assert stored.last_usage.cached_prompt_tokens == 0


def test_prefix_store_budget_evicts_and_results_do_not_change(tiny_dir):
    small = HFBackend(tiny_dir, device="cpu", dtype="fp32", autocast=False, prefix_cache_tokens=64)
    off = HFBackend(tiny_dir, device="cpu", dtype="fp32", autocast=False, prefix_cache_tokens=0)
    assert off.prefix_store is None
    for prompt in SHARED_PROMPTS + SHARED_PROMPTS[::-1]:
        assert small.generate([prompt], max_new_tokens=5) == off.generate([prompt], max_new_tokens=5)
        assert small.prefix_store.tokens <= 64
    # within one call a shared head is still prefilled once without a cross-call store
    off.generate(SHARED_PROMPTS, max_new_tokens=2)
    assert off.last_usage.cached_prompt_tokens > 0


def test_scoring_rows_with_and_without_stored_prefixes_run_in_separate_forwards(tiny_dir, monkeypatch):
    """A scoring batch mixing rows that start from a stored head (short tails) and rows
    that have none (long tails) is split by tail length; the scores do not change."""
    stored = HFBackend(tiny_dir, device="cpu", dtype="fp32", autocast=False, prefix_cache_tokens=4096)
    plain = HFBackend(tiny_dir, device="cpu", dtype="fp32", autocast=False, prefix_cache_tokens=0)
    plain.prefix_sharing = False
    head = SHARED_PROMPTS[0]
    stored.generate([head], max_new_tokens=2)  # the head is now stored
    prompts = [head + " Candidate: stop. Answer:", SHARED_PROMPTS[3] + " Answer:", "Go. Answer:"]
    continuations = [" True", " False and more words here", " True"]
    widths = []
    original = HFBackend._forward_rows

    def counting(self, prompt_ids, *args, **kwargs):
        widths.append(len(prompt_ids))
        return original(self, prompt_ids, *args, **kwargs)

    monkeypatch.setattr(HFBackend, "_forward_rows", counting)
    got = stored.score(prompts, continuations)
    assert len(widths) >= 2 and sum(widths) == len(prompts)  # more than one forward, every row once
    assert got == pytest.approx(plain.score(prompts, continuations), abs=1e-4)
    choices = [[" True", " False"]] * 3
    assert sum(stored.score_choices_batch(prompts, choices), []) == pytest.approx(
        sum(plain.score_choices_batch(prompts, choices), []), abs=1e-5)
