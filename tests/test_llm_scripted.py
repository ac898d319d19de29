"""ScriptedBackend: deterministic rules, seeded sampling, consistent scores."""

from __future__ import annotations

import math
from collections import Counter

import pytest

from dvvln.llm.base import LLMBackend
from dvvln.llm.choices import normalize_logprobs, score_choices
from dvvln.llm.scripted import UNSEEN_LOGPROB, ScriptedBackend


def tf_backend():
    return ScriptedBackend.from_rules(
        [(r"True or False", [("True", 3.0), ("False", 1.0)]), (r"Masked entity", {"kitchen": 1.0})],
        default="Prediction: stairs. View match: B supports the prediction. Action: B.",
    )


def test_protocol_and_greedy():
    backend = tf_backend()
    assert isinstance(backend, LLMBackend)
    out = backend.generate(["Answer True or False:", "Masked entity:", "Go"], n=2)
    assert out[0] == ["True", "True"]
    assert out[1] == ["kitchen", "kitchen"]
    assert out[2][0].endswith("Action: B.")


def test_sampling_follows_weights_and_is_seeded():
    backend = tf_backend()
    prompt = "Answer True or False:"
    first = backend.generate([prompt], n=400, temperature=1.0, seed=11)[0]
    assert backend.generate([prompt], n=400, temperature=1.0, seed=11)[0] == first
    assert backend.generate([prompt], n=400, temperature=1.0, seed=12)[0] != first
    share = Counter(first)["True"] / 400
    assert 0.68 < share < 0.82  # p = 0.75
    # low temperature sharpens towards the mode, top_p=0.5 keeps only it
    cold = Counter(backend.generate([prompt], n=200, temperature=0.2, seed=1)[0])["True"] / 200
    assert cold > 0.97
    assert set(backend.generate([prompt], n=50, temperature=1.0, top_p=0.5, seed=2)[0]) == {"True"}
    # independent of batch composition
    batch = backend.generate(["Go", prompt], n=400, temperature=1.0, seed=11)
    assert batch[1] == first


def test_stop_and_length_limits():
    backend = tf_backend()
    text = backend.generate(["Go"], stop=[". View"])[0][0]
    assert text == "Prediction: stairs"
    short = backend.generate(["Go"], max_new_tokens=3)[0][0]
    assert short == "Prediction: stairs"


def test_score_matches_generation_distribution():
    backend = tf_backend()
    prompt = "True or False?"
    values = backend.score([prompt, prompt, prompt, prompt], ["True", " False", "Maybe", ""])
    assert values[0] == pytest.approx(math.log(0.75))
    assert values[1] == pytest.approx(math.log(0.25))
    assert values[2] == UNSEEN_LOGPROB
    assert values[3] == 0.0
    assert score_choices(backend, [prompt], [["True", "False"]]) == [pytest.approx([0.75, 0.25])]
    assert backend.usage.calls == 2


def test_custom_scorer_and_bad_alternatives():
    backend = ScriptedBackend(lambda p: ["a", "b"], scorer=lambda p, c: -float(len(c)))
    assert backend.score(["x"], ["abc"]) == [-3.0]
    broken = ScriptedBackend(lambda p: [("a", -1.0)])
    with pytest.raises(ValueError, match="prompt 0"):
        broken.generate(["x"])
    with pytest.raises(ValueError, match="no alternatives"):
        ScriptedBackend(lambda p: []).generate(["x"])


def test_normalize_logprobs():
    assert normalize_logprobs([math.log(1), math.log(3)]) == pytest.approx([0.25, 0.75])
    assert normalize_logprobs([-1e9, -1e9 - math.log(3)]) == pytest.approx([0.75, 0.25])
    assert normalize_logprobs([float("-inf")] * 2) == [0.5, 0.5]
