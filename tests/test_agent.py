import pytest

from dvvln.agent.entities import LexicalEntityExtractor, salient_entities
from dvvln.agent.navigator import Navigator, NavigatorConfig
from dvvln.agent.parser import parse_cot, parse_true_false
from dvvln.agent.selectors import AdaptiveDualSelector, best_index, make_selector
from dvvln.agent.verification import Candidate
from dvvln.env.captions import NavGPTCaptions
from dvvln.env.graph import GraphStore
from dvvln.env.observations import ObservationBuilder, forward_letter
from tests.scripted import RuleBackend, cot, log, prompt_kind

LETTERS = ["A", "B", "C", "D"]


@pytest.mark.parametrize(
    "text, action, source",
    [
        (" Prediction: sofa. View match: B supports the prediction. Action: B.", "B", "action"),
        ("prediction: sofa view match: c action: (c)", "C", "action"),
        ("Prediction: hall. View match: B supports. Action: stop.", "A", "action"),
        ("Prediction: hall. View match: D supports the prediction.", "D", "view_match"),
        ("Prediction: hall. View match: D supports. Action: Z.", "D", "view_match"),
        ("Prediction: hall. View match: Q. Action: Z.", None, "unparsable"),
        ("Action: go forward", None, "unparsable"),
        ("", None, "unparsable"),
        ("I think we should go to the kitchen", None, "unparsable"),
        ("Action:B", "B", "action"),
    ],
)
def test_parser_tolerates_small_deviations(text, action, source):
    parsed = parse_cot(text, LETTERS)
    assert parsed.action == action and parsed.source == source


def test_parser_reads_prediction():
    assert parse_cot(" Prediction: the red chair. View match: B supports. Action: B.", LETTERS).prediction == "the red chair"


@pytest.mark.parametrize("text, verdict", [(" True", True), ("false.", False), (" yes", True), ("maybe", None), ("", None)])
def test_true_false_parser(text, verdict):
    assert parse_true_false(text) is verdict


def test_lexical_entities_and_window():
    entities = LexicalEntityExtractor().extract(["Walk past the sofa, turn left at the blue painting and stop by the bathroom door."])[0]
    assert entities == ["sofa", "blue painting", "bathroom door"]
    assert salient_entities(entities, 0, 2) == ["sofa", "blue painting"]
    assert salient_entities(entities, 5, 2) == ["blue painting", "bathroom door"]
    assert salient_entities(entities, 1, 9) == entities


def _contexts(line_world, navigator, instruction="Walk past the sofa and stop at the door."):
    graph = GraphStore(line_world / "matterport" / "connectivity").get("scanA")
    obs = ObservationBuilder(NavGPTCaptions(line_world)).observe(graph, "B", 0.0)  # options A stop, B C D moves
    return [navigator.context("ep", 0, instruction, obs, [])]


def test_all_agree_skips_verification(line_world):
    backend = RuleBackend(nav=lambda p: [cot("C")], tfv=lambda *a: pytest.fail("TFV must not run"))
    navigator = Navigator(backend, make_selector("dual", K=4, P=4, R=2))
    (decision,) = navigator.decide(_contexts(line_world, navigator))
    assert decision.letter == "C" and decision.skipped and not decision.verified
    assert decision.candidates[0].votes == 4
    assert navigator.counts["skipped_verification"] == 1
    assert backend.usage.calls == 1


def _dual(line_world, nav, tfv, mev, selector="dual"):
    backend = RuleBackend(nav=nav, tfv=tfv, mev=mev)
    navigator = Navigator(backend, make_selector(selector, K=4, P=4, R=2))
    (decision,) = navigator.decide(_contexts(line_world, navigator))
    return decision, backend


TFV = {"B": "TTFF", "C": "TFFF", "D": "TTFF"}


def test_tie_goes_to_higher_tfv_then_earliest(line_world):
    # S: B = 2 + 1 = 3, C = 1 + 2 = 3, D = 2 + 1 = 3: C loses on TFV, B beats D as the earlier candidate
    mev_hits = {"B": 1, "C": 2, "D": 1}
    decision, backend = _dual(
        line_world,
        nav=lambda p: [cot("B"), cot("C"), cot("C"), cot("D")],
        tfv=lambda letter, i, p: " True" if TFV[letter][i] == "T" else " False",
        mev=lambda letter, i, p: " sofa" if i < mev_hits[letter] and "[MASK] and" in p else " lamp",
    )
    assert [c.letter for c in decision.candidates] == ["B", "C", "D"]
    assert [c.score for c in decision.candidates] == [3, 3, 3]
    assert decision.letter == "B"
    assert decision.candidates[0].tfv_pattern == "TTFF"
    assert decision.candidates[1].mev_pattern == "TTFF|FFFF"
    # one call for navigation, one for all TFV prompts, one for all MEV prompts
    assert [kind for kind, _ in backend.calls] == ["generate:nav", "generate:tfv", "generate:mev"]


def test_higher_score_wins_over_votes(line_world):
    decision, _ = _dual(
        line_world,
        nav=lambda p: [cot("B"), cot("B"), cot("B"), cot("D")],
        tfv=lambda letter, i, p: " True" if letter == "D" else " False",
        mev=lambda letter, i, p: " lamp",
    )
    assert decision.letter == "D" and decision.verified
    vote, _ = _dual(line_world, nav=lambda p: [cot("B"), cot("B"), cot("B"), cot("D")], tfv=None, mev=None, selector="vote")
    assert vote.letter == "B"


def test_vote_ties_go_to_earliest(line_world):
    decision, _ = _dual(line_world, nav=lambda p: [cot("D"), cot("B"), cot("B"), cot("D")], tfv=None, mev=None, selector="vote")
    assert decision.letter == "D"


def test_unparsable_samples_fall_back_deterministically(line_world):
    backend = RuleBackend(nav=lambda p: ["no idea", "Action: go"])
    navigator = Navigator(backend, make_selector("dual", K=4))
    contexts = _contexts(line_world, navigator)
    (decision,) = navigator.decide(contexts)
    assert decision.fallback and decision.letter == forward_letter(contexts[0].observation) == "B"  # straight ahead
    assert navigator.counts["fallback_decisions"] == 1 and navigator.counts["samples_unparsable"] == 4


def test_expected_mode_uses_one_scored_pass(line_world):
    p_true = {"B": 0.2, "C": 0.9}

    def logp(kind, letter, continuation):
        if kind == "tfv":
            return log(p_true[letter]) if continuation == " True" else log(1 - p_true[letter])
        return log(0.1)

    backend = RuleBackend(nav=lambda p: [cot("B"), cot("C")], logp=logp)
    navigator = Navigator(backend, make_selector("dual-ev", K=4, P=4, R=2))
    (decision,) = navigator.decide(_contexts(line_world, navigator))
    assert decision.letter == "C"
    assert decision.candidates[1].tfv_score == pytest.approx(4 * 0.9)
    assert decision.candidates[0].mev_score == pytest.approx(2 * 4 * 0.1)
    assert all(kind in ("generate:nav", "score") for kind, _ in backend.calls)


class GreedyAwareBackend(RuleBackend):
    """The temperature-0 decode answers B; samples answer C, D, C."""

    def generate(self, prompts, n=1, temperature=0.0, **kw):
        if prompt_kind(prompts[0]) == "nav":
            self.nav = (lambda p: [cot("B")]) if temperature == 0 else (lambda p: [cot("C"), cot("D"), cot("C")])
            self.temperatures.append((temperature, n))
        return super().generate(prompts, n=n, temperature=temperature, **kw)


@pytest.mark.parametrize("greedy_candidate", [False, True])
def test_greedy_candidate_puts_the_direct_decode_first(line_world, greedy_candidate):
    backend = GreedyAwareBackend(nav=None, tfv=lambda *a: " False", mev=lambda *a: " lamp")
    backend.temperatures = []
    navigator = Navigator(backend, make_selector("dual", K=4, P=2), config=NavigatorConfig(greedy_candidate=greedy_candidate))
    (decision,) = navigator.decide(_contexts(line_world, navigator))
    if greedy_candidate:
        # one greedy decode and K - 1 samples; all scores tie, so the earliest (the direct decode) wins
        assert backend.temperatures == [(0.0, 1), (0.2, 3)]
        assert [c.letter for c in decision.candidates] == ["B", "C", "D"] and decision.letter == "B"
        assert len(decision.samples) == 4
    else:
        assert backend.temperatures == [(0.2, 4)]
        assert [c.letter for c in decision.candidates] == ["C", "D"] and decision.letter == "C"


def test_predicted_salience_masks_the_candidates_landmarks(line_world):
    # the window at step 0 masks "sofa"; the candidates predicted "door" (B) and "sofa" (C)
    instruction = "Walk past the sofa and stop at the door."
    masked_seen = []

    def mev(letter, i, prompt):
        masked_seen.append(prompt.split("Instruction: ", 1)[1].split(" Observation:", 1)[0])
        return " door" if letter == "B" else " sofa"

    def decide(salience, R):
        masked_seen.clear()
        backend = RuleBackend(nav=lambda p: [cot("B", "door"), cot("C", "sofa"), cot("C", "sofa"), cot("B", "door")],
                              tfv=lambda *a: " False", mev=mev)
        navigator = Navigator(backend, make_selector("mev", K=4, P=2, R=R, salience=salience))
        (decision,) = navigator.decide(_contexts(line_world, navigator, instruction))
        return decision, sorted(set(masked_seen))

    window, masked = decide("window", 1)
    assert masked == ["Walk past the [MASK] and stop at the door."] and window.letter == "C"
    predicted, masked = decide("predicted", 1)
    assert masked == ["Walk past the sofa and stop at the [MASK]."] and predicted.letter == "B"
    assert [c.mev_pattern for c in predicted.candidates] == ["TT", "FF"]
    # R = 2: both predictions, every candidate checked on both, in the same order
    both, masked = decide("predicted", 2)
    assert len(masked) == 2 and [c.mev_pattern for c in both.candidates] == ["TT|FF", "FF|TT"]
    with pytest.raises(ValueError, match="salience"):
        make_selector("mev", salience="nearest")


def test_predicted_salience_falls_back_to_the_window(line_world):
    # a prediction the instruction does not contain cannot be masked: the window's entity is
    backend = RuleBackend(nav=lambda p: [cot("B", "garage"), cot("C", "garage")], tfv=lambda *a: " False",
                          mev=lambda letter, i, p: " sofa" if letter == "C" else " lamp")
    navigator = Navigator(backend, make_selector("mev", K=4, P=2, R=1, salience="predicted"))
    contexts = _contexts(line_world, navigator)
    (decision,) = navigator.decide(contexts)
    assert decision.letter == "C" and contexts[0].predictions == ["garage"]
    assert contexts[0].masked_cache[("predicted", 1)][0][0] == "sofa"


def test_adaptive_budget_stops_when_settled(line_world):
    backend = RuleBackend(
        nav=lambda p: [cot("B"), cot("C")],
        tfv=lambda letter, i, p: " True" if letter == "C" else " False",
        mev=lambda letter, i, p: " sofa" if letter == "C" else " lamp",
    )
    selector = make_selector("dual-adaptive", K=4, P=6, R=1)
    assert isinstance(selector, AdaptiveDualSelector)
    navigator = Navigator(backend, selector)
    (decision,) = navigator.decide(_contexts(line_world, navigator))
    assert decision.letter == "C"
    # after round r, C leads by 2r; B could still gain 2 * (6 - r): settled once 2r > 12 - 2r, i.e. r = 4
    assert selector.rounds_used == [4]
    assert decision.candidates[1].tfv_pattern == "TTTT"


def test_best_index_rule():
    a, b, c = Candidate("B", "", None), Candidate("C", "", None), Candidate("D", "", None)
    a.tfv_score, a.mev_score = 1, 3
    b.tfv_score, b.mev_score = 3, 1
    c.tfv_score, c.mev_score = 3, 1
    assert best_index([a, b, c]) == 1


def test_unknown_selector():
    with pytest.raises(ValueError, match="unknown selector"):
        make_selector("best")


@pytest.mark.parametrize("example", [True, False])
def test_tfv_prompts_extend_the_prompt_the_candidates_came_from(line_world, example):
    """So a backend with a prefix store computes only the candidate and the question."""
    seen = []

    def tfv(letter, index, prompt):
        seen.append(prompt)
        return " True"

    backend = RuleBackend(nav=lambda p: [cot("B"), cot("C")], tfv=tfv, mev=lambda *a: " door")
    navigator = Navigator(backend, make_selector("tfv", K=2, P=1), config=NavigatorConfig(in_context_example=example))
    contexts = _contexts(line_world, navigator)
    navigator.decide(contexts)
    navigation = navigator.prompt(contexts[0])
    assert contexts[0].navigation_prompt == navigation
    assert len(seen) == 2 and all(p.startswith(navigation + " Prediction:") for p in seen)
    assert ("Walk past the sofa and stop at the bathroom door." in navigation) is example
