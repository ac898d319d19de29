"""GrowingLayer: the in-place KV cache layer must behave exactly like transformers'
DynamicLayer, and the HF backend's outputs must not depend on which one it uses."""

from __future__ import annotations

import pytest
import torch
from transformers.cache_utils import DynamicLayer

import dvvln.llm.prefill as hf_module
from dvvln.llm.hf import HFBackend
from dvvln.llm.prefill import new_cache
from dvvln.llm.kv_cache import GrowingLayer
from dvvln.llm.tiny import build_tiny_llama

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def _states(rows, length, seed, dtype=torch.float32):
    generator = torch.Generator().manual_seed(seed)
    return torch.randn((rows, 2, length, 4), generator=generator).to(dtype)


def test_appends_regrowth_and_batch_ops_match_dynamic_layer():
    stock, growing = DynamicLayer(), GrowingLayer(headroom=2)
    for step, length in enumerate([5, 1, 1, 3, 1, 7]):  # regrows twice past the headroom
        k, v = _states(3, length, step), _states(3, length, 100 + step)
        expected = stock.update(k, v)
        got = growing.update(k, v)
        assert all(torch.equal(a, b) for a, b in zip(expected, got))
        assert growing.get_seq_length() == stock.get_seq_length()
    stock.batch_repeat_interleave(2)
    growing.batch_repeat_interleave(2)
    index = torch.tensor([5, 0, 3])
    stock.batch_select_indices(index)
    growing.batch_select_indices(index)
    k, v = _states(3, 1, 9), _states(3, 1, 10)
    assert all(torch.equal(a, b) for a, b in zip(stock.update(k, v), growing.update(k, v)))
    stock.crop(-4)
    growing.crop(-4)
    assert torch.equal(stock.keys, growing.keys) and torch.equal(stock.values, growing.values)


def test_keys_are_kept_in_the_values_dtype():
    layer = GrowingLayer()
    keys, values = layer.update(_states(2, 3, 0), _states(2, 3, 1, torch.bfloat16))
    assert keys.dtype == values.dtype == torch.bfloat16
    assert torch.equal(keys, _states(2, 3, 0).to(torch.bfloat16))


def test_start_gives_zeroed_states_to_fill_in_place():
    layer = GrowingLayer(headroom=4)
    keys, values = layer.start((2, 2, 3, 4), torch.float32, "cpu")
    assert layer.get_seq_length() == 3 and not keys.any() and not values.any()
    keys[1, :, 1:] = 1.0
    assert layer.keys[1, :, 1:].eq(1.0).all()
    grown_keys, _ = layer.update(_states(2, 5, 0), _states(2, 5, 1))  # past the headroom
    assert grown_keys.shape[2] == 8 and grown_keys[1, :, 1:3].eq(1.0).all()


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    return build_tiny_llama(tmp_path_factory.mktemp("tiny-kv") / "model", seed=0)


PROMPTS = ["Walk past the kitchen and stop at the bottom of the stairs. Output:",
           "Walk past the kitchen and stop at the sofa. Output:", "Go"]


def _run(backend):
    backend.clear_prefix_cache()
    sampled = backend.generate(PROMPTS, n=3, temperature=0.9, top_p=0.95, max_new_tokens=70, seed=4)
    greedy = backend.generate(PROMPTS, max_new_tokens=70)  # past the default headroom: regrows
    scores = backend.score(PROMPTS, [" True"] * 3)
    extended = [p + " Prediction: door." for p in PROMPTS]  # starts from the stored prompts
    choices = backend.score_choices_batch(extended, [[" True", " False"]] * 3)
    return sampled, greedy, scores, choices


@pytest.mark.parametrize("autocast", [False, True], ids=["fp32", "bf16-autocast"])
def test_backend_results_identical_with_the_stock_cache(tiny_dir, monkeypatch, autocast):
    backend = HFBackend(tiny_dir, device="cpu", dtype="fp32", autocast=autocast)
    assert all(isinstance(layer, GrowingLayer) for layer in new_cache(backend.model).layers)
    growing = _run(backend)
    monkeypatch.setattr(hf_module, "growing_cache", lambda cache, headroom=0: cache)
    assert all(type(layer) is DynamicLayer for layer in new_cache(backend.model).layers)
    stock = _run(backend)
    assert growing == stock  # bit-identical: attention reads the same (bf16-rounded) keys


def test_bf16_weight_copies_and_gqa_attention_change_no_result(tiny_dir):
    """The owned-model speedups under autocast (projection weights cast once, KV heads
    broadcast in masked forwards) against the same weights wrapped as-is."""
    fast = HFBackend(tiny_dir, device="cpu", dtype="fp32", autocast=True)
    assert fast.bf16_weights > 0 and fast.gqa_attention
    assert fast.model.lm_head.weight.dtype == torch.bfloat16
    assert fast.model.get_input_embeddings().weight.dtype == torch.float32
    reference_model = HFBackend(tiny_dir, device="cpu", dtype="fp32", autocast=False).model
    reference_model.set_attn_implementation("sdpa")  # the constructor switched it; from_model does not
    reference = HFBackend.from_model(reference_model, fast.tokenizer, autocast=True, prefix_cache_tokens=32768,
                                     exact_scores=True)
    assert reference.bf16_weights == 0 and not reference.gqa_attention
    assert fast.info()["exact_scoring_head"] and reference.info()["exact_scoring_head"]
    assert reference_model.config._attn_implementation == "sdpa"
    assert fast.info()["parameters"] == reference.info()["parameters"]
    assert _run(fast) == _run(reference)


def test_scores_under_autocast_use_fp32_logits_and_decoding_keeps_the_bf16_head(tiny_dir):
    """bf16 logits quantise probabilities (verifier scores tie); scoring calls compute
    the head in fp32 on the fp32 weights, generation is untouched."""
    fast = HFBackend(tiny_dir, device="cpu", dtype="fp32", autocast=True)
    plain_model = HFBackend(tiny_dir, device="cpu", dtype="fp32", autocast=False).model
    plain_model.set_attn_implementation("sdpa")
    bf16_logits = HFBackend.from_model(plain_model, fast.tokenizer, autocast=True, prefix_cache_tokens=32768)
    assert not bf16_logits.info()["exact_scoring_head"]
    prompt, continuation = PROMPTS[0], " the stairs"
    context, scored = fast._split_pair(prompt, continuation)
    ids = torch.tensor([context + scored])
    with torch.no_grad():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            hidden = plain_model.model(input_ids=ids).last_hidden_state
        logits = torch.nn.functional.linear(hidden.float(), plain_model.get_input_embeddings().weight.float())
    logprobs = torch.log_softmax(logits[0, len(context) - 1 : -1], dim=-1)
    expected = float(logprobs.gather(1, torch.tensor(scored).view(-1, 1)).sum())
    exact = fast.score([prompt], [continuation])[0]
    rounded = bf16_logits.score([prompt], [continuation])[0]
    assert exact == pytest.approx(expected, abs=1e-4)
    assert abs(rounded - expected) > abs(exact - expected)
    assert fast.score_choices(prompt, [" True", " False"]) != bf16_logits.score_choices(prompt, [" True", " False"])
    assert not fast._exact_head.exact  # switched off again after the call
    for backend in (fast, bf16_logits):
        backend.clear_prefix_cache()
    assert fast.generate(PROMPTS, max_new_tokens=20) == bf16_logits.generate(PROMPTS, max_new_tokens=20)


def test_samples_that_agree_share_a_decoded_row(tiny_dir):
    backend = HFBackend(tiny_dir, device="cpu", dtype="fp32", autocast=False)
    prompts = PROMPTS
    results = {}
    for merge in (True, False):
        backend.merge_samples = merge
        backend.decoded_rows = 0
        backend.clear_prefix_cache()
        sampled = backend.generate(prompts, n=4, temperature=0.3, max_new_tokens=12, seed=1)
        greedy = backend.generate(prompts, n=3, max_new_tokens=12)
        results[merge] = (sampled, greedy, backend.decoded_rows)
    assert results[True][:2] == results[False][:2]
    assert results[True][2] < results[False][2]
