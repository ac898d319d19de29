"""Prompt and target builders shared by the navigator, the verifiers and training.

One module owns every text format so the agent at inference time and the training
sets written by :mod:`dvvln.train.labels` can never drift apart. Layering: the agent
layer sits below ``train``, so training imports these builders from here.

Formats (paper, section III-B):

    Input: Instruction: {I} Observation: [A. stop, B. go forward to <...>] History: {H}
    Output: Prediction: {landmark}. View match: {X} supports the prediction. Action: {X}.

TFV (True-False verification) is the navigation prompt, the candidate as its output and
a question; MEV (masked-entity verification) has its own task line, since its
instruction is masked.

Every prompt ends with a cue (``Output:``, ``Answer:``, ``Masked entity:``) and every
target starts with a space, so ``prompt + target`` is the text the model is trained on
and generation continues exactly where training supervised it.
"""

from __future__ import annotations

import re
from typing import Sequence

from dvvln.env.observations import DIRECTIONS, option_letter

TASKS = ("pred", "vm", "act", "cot", "tfv", "mev")
"""Task names used in the training JSONL: three pretraining tasks, the full CoT and
the two verifier tasks."""

PRETRAIN_TASKS = ("pred", "vm", "act")
FINETUNE_TASKS = ("cot",)
VERIFIER_TASKS = ("tfv", "mev")

NAVIGATION_TASK_LINE = (
    "Navigate a house by following the instruction. Think in three steps: predict the "
    "next landmark, match it to an option, then choose the action letter."
)

_TASK_LINES = {
    "pred": "Navigate a house by following the instruction. Predict the landmark you will see next.",
    "vm": "Navigate a house by following the instruction. Name the option whose view matches what comes next.",
    "act": "Navigate a house by following the instruction. Choose the action letter for the next step.",
    "cot": NAVIGATION_TASK_LINE,
}

TFV_QUESTION = "Is this output the correct next step? Answer:"
"""Asked after a candidate's chain of thought, appended to the navigation prompt itself."""

MEV_TASK_LINE = (
    "One landmark of the instruction is hidden as [MASK]. Assume the candidate action "
    "was taken and name the hidden landmark."
)

MASK_TOKEN = "[MASK]"

MEV_ACTION_PREFIX = "Action taken: "
"""Starts the line of an MEV prompt that names the candidate action."""

IN_CONTEXT_EXAMPLE = (
    "Input: Instruction: Walk past the sofa and stop at the bathroom door. "
    "Observation: [A. stop, B. go forward to <a sofa>, C. turn right to <a bathroom door>] "
    "History: Step 1. go forward to <a sofa>.\n"
    "Output: Prediction: bathroom door. View match: C supports the prediction. Action: C."
)

_LETTERED = re.compile(r"^([A-Z]{1,2})\. \S")
_LETTER = re.compile(r"^[A-Z]{1,2}$")


def letter_options(texts: Sequence[str]) -> list[str]:
    """Prefix option descriptions with their letters: ["stop", "go ..."] -> ["A. stop", "B. go ..."]."""
    return [f"{option_letter(i)}. {text}" for i, text in enumerate(texts)]


def _check_options(observation_options: Sequence[str]) -> None:
    if not observation_options:
        raise ValueError("an observation needs at least one option (A. stop)")
    for i, option in enumerate(observation_options):
        match = _LETTERED.match(option)
        if match is None or match.group(1) != option_letter(i):
            raise ValueError(
                f"option {i} must start with '{option_letter(i)}. ' (got {option!r}); "
                "use letter_options() to letter plain descriptions"
            )


def format_observation(observation_options: Sequence[str]) -> str:
    _check_options(observation_options)
    return "[" + ", ".join(observation_options) + "]"


_QUERY_OBSERVATION = re.compile(r"Observation: \[(.*?)\] History:", re.DOTALL)
_OPTION_BOUNDARY = re.compile(r", (?=[A-Z]{1,2}\. (?:stop\b|go |turn ))")


def prompt_observation_options(prompt: str) -> list[str]:
    """The lettered options of a prompt's last observation (the query's, after any
    in-context example): the inverse of :func:`format_observation` for code that has
    only prompt text, e.g. label records. Empty when the prompt has no observation."""
    found = _QUERY_OBSERVATION.findall(prompt)
    return _OPTION_BOUNDARY.split(found[-1]) if found else []


_QUERY_INPUT = re.compile(r"Input: Instruction: (.*?) Observation: \[.*?\] History: (.*?)(?:\nOutput:|$)", re.DOTALL)
_HISTORY_DIRECTION = re.compile(r"Step \d+\. (" + "|".join(DIRECTIONS) + r") to <")


def prompt_instruction(prompt: str) -> str:
    """The instruction of a prompt's query (after any in-context example); "" when none."""
    found = _QUERY_INPUT.findall(prompt)
    return found[-1][0] if found else ""


def prompt_history_directions(prompt: str) -> list[str]:
    """The direction phrases of the moves a prompt's query lists as its History, in order
    (the inverse of :func:`format_history` as far as directions go)."""
    found = _QUERY_INPUT.findall(prompt)
    return _HISTORY_DIRECTION.findall(found[-1][1]) if found else []


def option_caption(option: str) -> str:
    """The caption of one listed option: ``B. turn left to <a hallway>`` -> ``a hallway``
    (empty for stop)."""
    return option.split("<", 1)[1].rsplit(">", 1)[0] if "<" in option else ""


def format_history(history: Sequence[str]) -> str:
    """``Step 1. go forward to <...>. Step 2. ...``; ``none`` before the first move."""
    if not history:
        return "none."
    return " ".join(f"Step {i}. {text.rstrip('.')}." for i, text in enumerate(history, start=1))


def format_input(instruction: str, observation_options: Sequence[str], history: Sequence[str]) -> str:
    """The ``Input:`` line shared by every task."""
    instruction = " ".join(instruction.split())
    return (
        f"Input: Instruction: {instruction} Observation: {format_observation(observation_options)} "
        f"History: {format_history(history)}"
    )


def build_navigation_prompt(
    instruction: str,
    observation_options: list[str],
    history: list[str],
    in_context_example: bool = True,
) -> str:
    """The paper's navigation prompt; the model continues with :func:`cot_target`."""
    return build_task_prompt("cot", instruction, observation_options, history, in_context_example)


def build_task_prompt(
    task: str,
    instruction: str,
    observation_options: Sequence[str],
    history: Sequence[str],
    in_context_example: bool = False,
) -> str:
    """Prompt for one of the navigation tasks (pred, vm, act, cot).

    The three pretraining tasks share the input and differ only in the task line, so a
    model learns each CoT step on its own before the full chain (paper, section IV-C).
    """
    if task not in _TASK_LINES:
        raise ValueError(f"unknown navigation task {task!r}: expected one of {sorted(_TASK_LINES)}")
    parts = [_TASK_LINES[task]]
    if in_context_example:
        parts.append(IN_CONTEXT_EXAMPLE)
    parts.append(format_input(instruction, observation_options, history))
    parts.append("Output:")
    return "\n".join(parts)


def _clean_landmark(landmark: str) -> str:
    text = " ".join(landmark.split()).strip().rstrip(".")
    if not text:
        raise ValueError("landmark must be a non-empty phrase")
    return text


def _check_letter(letter: str) -> str:
    if not _LETTER.match(letter):
        raise ValueError(f"action must be an option letter (A, B, ..., AA), got {letter!r}")
    return letter


def prediction_target(landmark: str) -> str:
    return f" Prediction: {_clean_landmark(landmark)}."


def view_match_target(letter: str) -> str:
    return f" View match: {_check_letter(letter)} supports the prediction."


def action_target(letter: str) -> str:
    return f" Action: {_check_letter(letter)}."


def cot_target(landmark: str, letter: str, view_letter: str | None = None) -> str:
    """`` Prediction: {U}. View match: {V} supports the prediction. Action: {a}.``"""
    view_letter = letter if view_letter is None else view_letter
    return prediction_target(landmark) + view_match_target(view_letter) + action_target(letter)


def task_target(task: str, landmark: str, letter: str) -> str:
    """Target text of a navigation task for a ground-truth landmark and action letter."""
    if task == "pred":
        return prediction_target(landmark)
    if task == "vm":
        return view_match_target(letter)
    if task == "act":
        return action_target(letter)
    if task == "cot":
        return cot_target(landmark, letter)
    raise ValueError(f"unknown navigation task {task!r}")


def build_tfv_prompt(
    instruction: str,
    observation_options: Sequence[str],
    history: Sequence[str],
    candidate_cot: str,
    in_context_example: bool = False,
) -> str:
    """True-False verification of one candidate chain of thought; target " True"/" False".

    The prompt is the navigation prompt, the candidate as its output, then the
    question: it starts with exactly the tokens the K samples were drawn from, so a
    backend that keeps prompt states across calls computes only the candidate and
    the question (see :mod:`dvvln.llm.prefix_cache`).
    """
    navigation = build_navigation_prompt(instruction, list(observation_options), list(history), in_context_example)
    return tfv_prompt_from_navigation(navigation, candidate_cot)


def tfv_prompt_from_navigation(navigation_prompt: str, candidate_cot: str) -> str:
    """:func:`build_tfv_prompt` from the navigation prompt the candidate answered."""
    if not navigation_prompt.endswith("Output:"):
        raise ValueError("a TFV prompt extends a navigation prompt, which ends with 'Output:'")
    return f"{navigation_prompt} {' '.join(candidate_cot.split())}\n{TFV_QUESTION}"


TFV_PROMPT_STYLE = "navigation+candidate"
"""The current TFV layout, recorded in the adapters trained on it. The first one
("task-line": its own task line, then the input, ``Candidate: ...``) shared no tokens
with the navigation prompt."""


def tfv_prompt_style(prompt: str) -> str:
    """Which TFV layout a prompt has: the current one or the earlier "task-line"."""
    return TFV_PROMPT_STYLE if prompt.rstrip().endswith(TFV_QUESTION) else "task-line"


def tfv_target(is_correct: bool) -> str:
    return " True" if is_correct else " False"


def mask_entity(instruction: str, entity: str) -> str:
    """Replace the first whole-word, case-insensitive occurrence of entity by [MASK]."""
    entity = " ".join(entity.split())
    if not entity:
        raise ValueError("cannot mask an empty entity")
    words = [re.escape(w) for w in entity.split(" ")]
    pattern = re.compile(r"(?<![\w])" + r"\s+".join(words) + r"(?![\w])", re.IGNORECASE)
    masked, count = pattern.subn(MASK_TOKEN, " ".join(instruction.split()), count=1)
    if count == 0:
        raise ValueError(f"entity {entity!r} does not occur in instruction {instruction!r}")
    return masked


def build_mev_prompt(
    masked_instruction: str,
    observation_options: Sequence[str],
    history: Sequence[str],
    candidate_action: str,
) -> str:
    """Masked-entity verification: recover the [MASK]ed entity assuming the candidate
    action (the full option text, e.g. ``C. turn right to <a door>``) was taken."""
    if MASK_TOKEN not in masked_instruction:
        raise ValueError(f"masked instruction has no {MASK_TOKEN}: {masked_instruction!r}")
    return "\n".join(
        [
            MEV_TASK_LINE,
            format_input(masked_instruction, observation_options, history),
            f"{MEV_ACTION_PREFIX}{' '.join(candidate_action.split())}",
            "Masked entity:",
        ]
    )


def mev_target(entity: str) -> str:
    return f" {_clean_landmark(entity)}"


_PUNCT = re.compile(r"[^\w\s]")


def normalize_entity(text: str) -> str:
    """Normalized form for MEV exact match: lowercase, no punctuation, single spaces."""
    return " ".join(_PUNCT.sub(" ", text.lower()).split())


# -- the same prompts as chat messages ---------------------------------------------------------

OUTPUT_CUE = "Output:"
MEV_CUE = "Masked entity:"
_EXAMPLE_INPUT, _EXAMPLE_OUTPUT = IN_CONTEXT_EXAMPLE.split("\n")
_SYSTEM_LINES = frozenset([*_TASK_LINES.values(), MEV_TASK_LINE])


def _message(role: str, content: str) -> dict:
    return {"role": role, "content": content}


def chat_messages(prompt: str) -> list[dict]:
    """A prompt of this module as chat messages, with the same content.

    The task line is the system message; the in-context example, when the prompt has
    it, a user/assistant pair; the step's input the user message. A TFV prompt goes on
    with the candidate as the assistant's answer and the question as a user message;
    an MEV prompt's user message is its input and the candidate action. The final cue
    (``Output:``, ``Masked entity:``) is where the assistant's turn starts, so it is
    not sent. Any other text is one user message. :func:`prompt_from_messages` is the
    inverse: ``prompt_from_messages(chat_messages(p)) == p``.
    """
    lines = prompt.split("\n")
    fallback = [_message("user", prompt)]
    if len(lines) < 3 or lines[0] not in _SYSTEM_LINES:
        return fallback
    messages = [_message("system", lines[0])]
    rest = lines[1:]
    if rest[:2] == [_EXAMPLE_INPUT, _EXAMPLE_OUTPUT]:
        messages += [_message("user", _EXAMPLE_INPUT),
                     _message("assistant", _EXAMPLE_OUTPUT[len(OUTPUT_CUE):].strip())]
        rest = rest[2:]
    if not rest or not rest[0].startswith("Input: "):
        return fallback
    step, tail = rest[0], rest[1:]
    if lines[0] == MEV_TASK_LINE:
        if len(tail) != 2 or not tail[0].startswith(MEV_ACTION_PREFIX) or tail[1] != MEV_CUE:
            return fallback
        return messages + [_message("user", f"{step}\n{tail[0]}")]
    if tail == [OUTPUT_CUE]:
        return messages + [_message("user", step)]
    if len(tail) == 2 and tail[0].startswith(OUTPUT_CUE + " ") and tail[1] == TFV_QUESTION:
        candidate = tail[0][len(OUTPUT_CUE) + 1:]
        return messages + [_message("user", step), _message("assistant", candidate), _message("user", TFV_QUESTION)]
    return fallback


def prompt_from_messages(messages: Sequence[dict]) -> str:
    """The completion prompt of :func:`chat_messages`' messages (its inverse)."""
    if len(messages) == 1 and messages[0]["role"] == "user":
        return messages[0]["content"]
    system, turns = messages[0]["content"], list(messages[1:])
    lines = [system]
    while len(turns) >= 2 and turns[1]["role"] == "assistant":
        lines += [turns[0]["content"], f"{OUTPUT_CUE} {turns[1]['content']}"]
        turns = turns[2:]
    if len(turns) == 1 and turns[0]["content"] == TFV_QUESTION:
        return "\n".join(lines + [TFV_QUESTION])
    if len(turns) != 1 or turns[0]["role"] != "user":
        raise ValueError("not the messages of a navigation, TFV or MEV prompt")
    return "\n".join(lines + [turns[0]["content"], MEV_CUE if system == MEV_TASK_LINE else OUTPUT_CUE])
