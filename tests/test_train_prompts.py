"""Prompt and target formats shared by training and the agent."""

from __future__ import annotations

import pytest

from dvvln.agent import prompts


OPTIONS = ["A. stop", "B. go forward to a sofa", "C. turn right to a bathroom door"]


def test_navigation_prompt_has_the_paper_format():
    text = prompts.build_navigation_prompt(
        "Walk past the sofa and stop at the bathroom door.", OPTIONS, ["go forward to a sofa"], in_context_example=False
    )
    lines = text.splitlines()
    assert lines[-2] == (
        "Input: Instruction: Walk past the sofa and stop at the bathroom door. "
        "Observation: [A. stop, B. go forward to a sofa, C. turn right to a bathroom door] "
        "History: Step 1. go forward to a sofa."
    )
    assert lines[-1] == "Output:"
    assert prompts.IN_CONTEXT_EXAMPLE not in text


def test_in_context_example_is_optional_and_precedes_the_query():
    with_example = prompts.build_navigation_prompt("Go.", OPTIONS, [], in_context_example=True)
    without = prompts.build_navigation_prompt("Go.", OPTIONS, [], in_context_example=False)
    assert prompts.IN_CONTEXT_EXAMPLE in with_example
    assert with_example.index(prompts.IN_CONTEXT_EXAMPLE) < with_example.index("Input: Instruction: Go.")
    assert len(without) < len(with_example)
    assert "History: none." in without


def test_cot_target_and_its_three_parts():
    assert prompts.cot_target("bathroom door", "C") == (
        " Prediction: bathroom door. View match: C supports the prediction. Action: C."
    )
    parts = [prompts.task_target(t, "bathroom door", "C") for t in ("pred", "vm", "act")]
    assert "".join(parts) == prompts.task_target("cot", "bathroom door", "C")
    assert prompts.task_target("pred", "sofa.", "B") == " Prediction: sofa."


def test_pretraining_tasks_differ_only_in_the_task_line():
    texts = {t: prompts.build_task_prompt(t, "Go.", OPTIONS, []) for t in ("pred", "vm", "act", "cot")}
    first_lines = {t.splitlines()[0] for t in texts.values()}
    rest = {"\n".join(t.splitlines()[1:]) for t in texts.values()}
    assert len(first_lines) == 4 and len(rest) == 1


def test_badly_lettered_options_are_rejected():
    with pytest.raises(ValueError, match="option 1 must start with 'B. '"):
        prompts.build_navigation_prompt("Go.", ["A. stop", "C. go forward to x"], [])
    with pytest.raises(ValueError, match="option letter"):
        prompts.action_target("c")
    assert prompts.letter_options(["stop", "go up to stairs"]) == ["A. stop", "B. go up to stairs"]


def test_tfv_and_mev_prompts():
    cot = prompts.cot_target("sofa", "B")
    tfv = prompts.build_tfv_prompt("Go to the sofa.", OPTIONS, [], cot)
    navigation = prompts.build_navigation_prompt("Go to the sofa.", OPTIONS, [], in_context_example=False)
    # the navigation prompt, the candidate as its output, then the question
    assert tfv == navigation + cot + "\n" + prompts.TFV_QUESTION
    assert tfv.endswith("Answer:")
    with_example = prompts.build_tfv_prompt("Go to the sofa.", OPTIONS, [], cot, in_context_example=True)
    assert with_example.startswith(prompts.build_navigation_prompt("Go to the sofa.", OPTIONS, []))
    with pytest.raises(ValueError, match="Output:"):
        prompts.tfv_prompt_from_navigation("not a navigation prompt", cot)
    assert prompts.tfv_target(True) == " True" and prompts.tfv_target(False) == " False"
    masked = prompts.mask_entity("Walk past the Sofa and stop at the bathroom  door.", "bathroom door")
    assert masked == "Walk past the Sofa and stop at the [MASK]."
    mev = prompts.build_mev_prompt(masked, OPTIONS, ["go forward to a sofa"], OPTIONS[2])
    assert "Action taken: C. turn right to a bathroom door" in mev and mev.endswith("Masked entity:")
    assert prompts.mev_target("bathroom door") == " bathroom door"


def test_mask_entity_matches_whole_words_only():
    assert prompts.mask_entity("the doorway and the door", "door") == "the doorway and the [MASK]"
    with pytest.raises(ValueError, match="does not occur"):
        prompts.mask_entity("walk to the kitchen", "bedroom")
    with pytest.raises(ValueError, match="no \\[MASK\\]"):
        prompts.build_mev_prompt("walk", OPTIONS, [], OPTIONS[1])


def test_normalize_entity():
    assert prompts.normalize_entity("  The Bathroom-Door. ") == "the bathroom door"


def test_tfv_prompt_style_tells_the_layouts_apart():
    current = prompts.build_tfv_prompt("Go to the sofa.", OPTIONS, [], prompts.cot_target("sofa", "B"))
    assert prompts.tfv_prompt_style(current) == prompts.TFV_PROMPT_STYLE
    earlier = ("Check a navigation decision. ...\nInput: Instruction: Go to the sofa. Observation: [A. stop] History: none.\n"
               "Candidate: Prediction: sofa. View match: B supports the prediction. Action: B.\n"
               "Is the candidate the correct next step? Answer:")
    assert prompts.tfv_prompt_style(earlier) == "task-line"


def test_prompt_observation_options_inverts_format_observation_for_the_query():
    options = prompts.letter_options(["stop", "go forward to <a sofa, a lamp>", "turn left to <a door, B. a sign>"])
    prompt = prompts.build_navigation_prompt("Walk past the sofa.", options, [], in_context_example=True)
    assert prompts.prompt_observation_options(prompt) == options  # the query's, not the example's
    assert prompts.prompt_observation_options("no observation here") == []
