"""Step-wise navigational CoT labels along expert trajectories (paper, section III-C).

For every episode the reference path is replayed (teacher forcing). At step t the
agent stands at ``path[t]`` facing the direction it arrived from (the episode's start
heading at t = 0); the env layer renders the lettered observation there. Labels:

- Action = View match = the letter of the option leading to ``path[t+1]``; "A" (stop)
  at the last step.
- Prediction = the instruction entity that best matches the next ground-truth view
  (the caption of the view toward ``path[t+1]``; at the last step the view straight
  ahead at the goal). With ``LabelConfig.prediction = "move"`` (not the paper's form)
  it names the option's move toward it as well ("turn left to the sofa", "stop at the
  sofa"), in the CoT, Pred and TFV candidates alike; MEV targets stay the entity.

From one step come records for the three pretraining tasks (pred, vm, act), the full
CoT (cot) and, as an explicit option that the paper does not use, verifier training
records (tfv: True for the ground-truth candidate, False for wrong ones; mev: recover
a masked entity given the ground-truth action).

Which entity MEV records mask (``LabelConfig.mev_mask``): ``random``, any instruction
entity, is the first design; most of them say nothing about the step's action, so a
verifier trained on them does not learn to tell candidates apart. ``landmark`` masks
the step's landmark (the entity the next expert view matches, what the agent's
"predicted" MEV salience masks at inference) and adds, for every TFV negative, a
record with the wrong action whose target is the entity that action's view matches
(skipped for stop, for a view with no caption, and when that entity is the landmark
itself): the model learns to name what the action leads to, so recovery succeeds
only for candidates whose view shows the masked landmark.

Which wrong options become TFV negatives (``LabelConfig.tfv_negative_pick``):
``random`` draws them uniformly (seeded per step); ``adjacent`` takes the options whose
letters stand next to the expert's (nearest first, the earlier letter on a tie). At
inference TFV only judges candidates the navigator sampled, and with straight-first
lettering those are nearly always neighbours: of the shipped r2r adapter's verified decisions on the
first 200 R2R val_seen episodes, 82% weighed ``A`` (stop) against ``B`` or ``B``
against ``C``; a random negative is as likely to be a "go back" view, which samples
rarely propose.
"""

from __future__ import annotations

import json
import os
import random
import tempfile
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Optional, Sequence

from dvvln.agent import prompts
from dvvln.agent.entities import EntityExtractor
from dvvln.env.datasets import Episode
from dvvln.env.graph import GraphStore
from dvvln.env.observations import Observation, ObservationBuilder, forward_letter
from dvvln.env.teacher import Teacher
from dvvln.train.entities import occurs_in
from dvvln.train.matching import EntityMatcher, ViewRef, pick_entity
from dvvln.train.offpath import off_path_states
from dvvln.train.replay import TrajectoryError, replay_episode

NAVIGATION_TASKS = ("pred", "vm", "act", "cot")
MEV_MASKS = ("random", "landmark")
TFV_NEGATIVE_PICKS = ("random", "adjacent")
PREDICTIONS = ("landmark", "move")


@dataclass
class LabelConfig:
    """What to write. Paper-faithful default: the four navigation tasks, no verifiers."""

    tasks: tuple[str, ...] = NAVIGATION_TASKS
    verifier: bool = False
    tfv_negatives: int = 1
    mev_entities: int = 1
    #: random (any instruction entity, the expert's action) or landmark (see the module doc)
    mev_mask: str = "random"
    #: random or adjacent (the wrong options lettered next to the expert's; see the module doc)
    tfv_negative_pick: str = "random"
    in_context_example: bool = False
    seed: int = 0
    #: seeded deviations from the reference path per episode, and the teacher-labelled
    #: states followed after each wrong move (train.offpath); 0 is expert states only
    off_path: int = 0
    off_path_follow: int = 2
    #: what the Prediction names: the landmark (the paper's form), or the move toward it
    #: as the options phrase it ("turn left to the sofa", "stop at the sofa")
    prediction: str = "landmark"

    def __post_init__(self) -> None:
        if self.off_path < 0 or self.off_path_follow < 1:
            raise ValueError("off_path must be >= 0 and off_path_follow >= 1")
        unknown = [t for t in self.tasks if t not in NAVIGATION_TASKS]
        if unknown:
            raise ValueError(f"unknown label tasks {unknown}: expected some of {NAVIGATION_TASKS}")
        if self.tfv_negatives < 0 or self.mev_entities < 0:
            raise ValueError("tfv_negatives and mev_entities must be >= 0")
        if self.mev_mask not in MEV_MASKS:
            raise ValueError(f"unknown mev_mask {self.mev_mask!r}: expected one of {', '.join(MEV_MASKS)}")
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"unknown prediction {self.prediction!r}: expected one of {', '.join(PREDICTIONS)}")
        if self.tfv_negative_pick not in TFV_NEGATIVE_PICKS:
            raise ValueError(f"unknown tfv_negative_pick {self.tfv_negative_pick!r}: "
                             f"expected one of {', '.join(TFV_NEGATIVE_PICKS)}")


def pick_tfv_negatives(options: Sequence, gt_letter: str, config: LabelConfig, rng: random.Random) -> list:
    """The wrong options a step's TFV False records are written for."""
    wrong = [o for o in options if o.letter != gt_letter]
    count = min(config.tfv_negatives, len(wrong))
    if config.tfv_negative_pick == "random":
        return rng.sample(wrong, count)
    letters = [o.letter for o in options]
    expert = letters.index(gt_letter)
    return sorted(wrong, key=lambda o: (abs(letters.index(o.letter) - expert), letters.index(o.letter)))[:count]


@dataclass
class StepLabel:
    """One teacher-forced step with its ground truth."""

    episode: Episode
    step: int
    observation: Observation
    history: list[str]
    gt_letter: str
    next_view: ViewRef
    entities: list[str]
    landmark: str = ""
    landmark_source: str = ""
    #: the deviation an off-path state comes from (train.offpath); None on the path
    deviation: Optional[int] = None

    @property
    def option_texts(self) -> list[str]:
        return [o.text for o in self.observation.options]

    @property
    def is_last(self) -> bool:
        return self.gt_letter == "A"

    @property
    def progress(self) -> float:
        steps = len(self.episode.reference_path) - 1
        return self.step / steps if steps > 0 else 1.0


@dataclass
class LabelStats:
    episodes: int = 0
    skipped_episodes: int = 0
    steps: int = 0
    records: Counter = field(default_factory=Counter)
    landmark_sources: Counter = field(default_factory=Counter)
    missing_captions: int = 0
    skip_reasons: Counter = field(default_factory=Counter)
    off_path_steps: int = 0

    def as_dict(self) -> dict:
        return {
            "off_path_steps": self.off_path_steps,
            "episodes": self.episodes,
            "skipped_episodes": self.skipped_episodes,
            "steps": self.steps,
            "records": dict(self.records),
            "landmark_sources": dict(self.landmark_sources),
            "missing_captions": self.missing_captions,
            "skip_reasons": dict(self.skip_reasons),
        }


def _caption_entities(extractor: EntityExtractor, captions: Sequence[Optional[str]]) -> list[list[str]]:
    texts = [c or "" for c in captions]
    return extractor.extract(texts) if texts else []


class LabelBuilder:
    """Turns episodes into step labels and JSONL records."""

    def __init__(
        self,
        graphs: GraphStore,
        observations: ObservationBuilder,
        extractor: EntityExtractor,
        matcher: EntityMatcher,
        config: Optional[LabelConfig] = None,
        chunk_episodes: int = 256,
    ):
        self.graphs = graphs
        self.observations = observations
        self.extractor = extractor
        self.matcher = matcher
        self.config = config or LabelConfig()
        self.chunk_episodes = chunk_episodes
        self.stats = LabelStats()
        self.teacher = Teacher()

    # -- labels ---------------------------------------------------------------
    def label_steps(self, episodes: Sequence[Episode]) -> list[StepLabel]:
        """Ground truth for every step of a batch of episodes (one extractor and one
        matcher call for the whole batch)."""
        entity_lists = self.extractor.extract([e.instruction for e in episodes])
        steps: list[StepLabel] = []
        for episode, entities in zip(episodes, entity_lists):
            try:
                replay = replay_episode(episode, self.graphs, self.observations)
            except TrajectoryError as error:
                self.stats.skipped_episodes += 1
                self.stats.skip_reasons[error.reason] += 1
                continue
            self.stats.episodes += 1
            for t, (observation, letter, history, view) in enumerate(replay):
                self.stats.missing_captions += observation.missing_captions
                steps.append(StepLabel(episode, t, observation, history, letter, view, list(entities)))
            if self.config.off_path:
                for state in off_path_states(episode, replay, self.graphs, self.observations, self.teacher,
                                             self.config.off_path, self.config.off_path_follow, self.config.seed):
                    self.stats.off_path_steps += 1
                    steps.append(StepLabel(episode, state.step, state.observation, state.history, state.letter,
                                           state.next_view, list(entities), deviation=state.deviation))
        with_entities = [s for s in steps if s.entities]
        scores = self.matcher.scores([(s.entities, s.next_view) for s in with_entities])
        for step, values in zip(with_entities, scores):
            step.landmark = step.entities[pick_entity(step.entities, values, step.progress)]
            step.landmark_source = "instruction"
        # No landmark in the instruction ("turn around and wait"): fall back to a phrase
        # of the next view's own caption, flagged in the record metadata.
        orphans = [s for s in steps if not s.entities]
        if orphans:
            caption_entities = _caption_entities(self.extractor, [s.next_view.caption for s in orphans])
            for step, found in zip(orphans, caption_entities):
                if found:
                    step.landmark, step.landmark_source = found[0], "caption"
                else:
                    step.landmark, step.landmark_source = "the goal" if step.is_last else "the next room", "default"
        for step in steps:
            self.stats.landmark_sources[step.landmark_source] += 1
        self.stats.steps += len(steps)
        return steps

    # -- records --------------------------------------------------------------
    def _base(self, step: StepLabel, task: str) -> dict:
        episode = step.episode
        return {
            "task": task,
            "episode_id": episode.episode_id,
            "step": step.step,
            "dataset": episode.dataset,
            "scan": episode.scan,
            "viewpoint": step.observation.viewpoint,
            "gt_letter": step.gt_letter,
            "landmark": step.landmark,
            "landmark_source": step.landmark_source,
            "n_options": len(step.observation.options),
            "directions": [o.direction for o in step.observation.options],
            # the instruction-free forward rule's letter here: the step-accuracy baseline
            "forward": forward_letter(step.observation),
            "option_order": step.observation.order,
            # the prompts' captions, which evaluation must build alike (train.adapter)
            "captions": self.observations.captions.name,
            "caption_words": self.observations.max_caption_words or 0,
            **({"off_path": True, "deviation": step.deviation} if step.deviation is not None else {}),
        }

    def predicted(self, step: StepLabel, landmark: str, letter: str) -> str:
        """The Prediction a candidate for ``letter`` writes (``LabelConfig.prediction``)."""
        if self.config.prediction == "landmark":
            return landmark
        option = step.observation.option(letter)
        assert option is not None, letter
        return f"stop at {landmark}" if option.is_stop else f"{option.direction} to {landmark}"

    def navigation_records(self, step: StepLabel) -> list[dict]:
        records = []
        for task in self.config.tasks:
            record = self._base(step, task)
            record["prompt"] = prompts.build_task_prompt(
                task, step.episode.instruction, step.option_texts, step.history,
                in_context_example=self.config.in_context_example and task == "cot",
            )
            record["target"] = prompts.task_target(task, self.predicted(step, step.landmark, step.gt_letter),
                                                   step.gt_letter)
            records.append(record)
        return records

    def verifier_records(self, steps: Sequence[StepLabel]) -> list[dict]:
        """TFV and MEV records for a batch of steps (explicit option, off by default)."""
        config = self.config
        plans = []
        queries = []
        for step in steps:
            off = "" if step.deviation is None else f":off{step.deviation}"
            rng = random.Random(f"{config.seed}:{step.episode.episode_id}:{step.step}{off}")
            negatives = pick_tfv_negatives(step.observation.options, step.gt_letter, config, rng)
            if config.mev_mask == "landmark":
                masked = [step.landmark] if step.landmark_source == "instruction" and config.mev_entities > 0 \
                    and occurs_in(step.landmark, step.episode.instruction) else []
            else:
                masked = [e for e in step.entities if occurs_in(e, step.episode.instruction)]
                masked = rng.sample(masked, min(config.mev_entities, len(masked)))
            plans.append((step, negatives, masked))
            for option in negatives:
                view = ViewRef(step.episode.scan, step.observation.viewpoint, option.heading, option.elevation,
                               None if option.caption_missing or option.is_stop else option.caption)
                queries.append((step.entities, view))
        # A wrong candidate's Prediction is what a model would say for that view: the
        # instruction entity best matching the wrong option's caption.
        with_entities = [q for q in queries if q[0]]
        scores = iter(self.matcher.scores(with_entities))
        records = []
        for step, negatives, masked in plans:
            wrong_landmarks: list[tuple[object, str]] = []
            positive = self._base(step, "tfv")
            candidate = prompts.cot_target(self.predicted(step, step.landmark, step.gt_letter), step.gt_letter).strip()
            positive.update(
                candidate_letter=step.gt_letter, label=True,
                prompt=prompts.build_tfv_prompt(step.episode.instruction, step.option_texts, step.history, candidate),
                target=prompts.tfv_target(True),
            )
            records.append(positive)
            for option in negatives:
                if step.entities:
                    values = next(scores)
                    landmark = step.entities[pick_entity(step.entities, values, step.progress)]
                else:
                    landmark = step.landmark
                negative = self._base(step, "tfv")
                candidate = prompts.cot_target(self.predicted(step, landmark, option.letter), option.letter).strip()
                negative.update(
                    candidate_letter=option.letter, label=False,
                    prompt=prompts.build_tfv_prompt(step.episode.instruction, step.option_texts, step.history, candidate),
                    target=prompts.tfv_target(False),
                )
                records.append(negative)
                wrong_landmarks.append((option, landmark))
            gt_option = step.observation.option(step.gt_letter)
            assert gt_option is not None
            for entity in masked:
                instruction = prompts.mask_entity(step.episode.instruction, entity)
                record = self._base(step, "mev")
                record.update(
                    masked_entity=entity, candidate_letter=step.gt_letter,
                    prompt=prompts.build_mev_prompt(instruction, step.option_texts, step.history, gt_option.text),
                    target=prompts.mev_target(entity),
                )
                records.append(record)
                if config.mev_mask != "landmark":
                    continue
                record["label"] = True
                for option, landmark in wrong_landmarks:
                    same = prompts.normalize_entity(landmark) == prompts.normalize_entity(entity)
                    if option.is_stop or option.caption_missing or same:
                        continue  # no view to name, or the view matches the landmark too: no contrast to learn
                    record = self._base(step, "mev")
                    record.update(
                        masked_entity=entity, candidate_letter=option.letter, label=False,
                        prompt=prompts.build_mev_prompt(instruction, step.option_texts, step.history, option.text),
                        target=prompts.mev_target(landmark),
                    )
                    records.append(record)
        return records

    def records(self, episodes: Iterable[Episode],
                on_episodes: Optional[Callable[[int], None]] = None) -> Iterator[dict]:
        """All records, episode chunk by chunk (bounded memory on 14k-episode splits);
        ``on_episodes(n)`` after each chunk's n episodes are labelled (progress)."""
        chunk: list[Episode] = []
        for episode in episodes:
            chunk.append(episode)
            if len(chunk) >= self.chunk_episodes:
                yield from self._chunk_records(chunk, on_episodes)
                chunk = []
        if chunk:
            yield from self._chunk_records(chunk, on_episodes)

    def _chunk_records(self, episodes: Sequence[Episode],
                       on_episodes: Optional[Callable[[int], None]] = None) -> Iterator[dict]:
        steps = self.label_steps(episodes)
        out = []
        for step in steps:
            out.extend(self.navigation_records(step))
        if self.config.verifier:
            out.extend(self.verifier_records(steps))
        for record in out:
            self.stats.records[record["task"]] += 1
        if on_episodes is not None:
            on_episodes(len(episodes))
        yield from out


def write_jsonl(records: Iterable[dict], path: Path | str) -> int:
    """Write records atomically (temp file in the same folder, then os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    count = 0
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            for record in records:
                handle.write(json.dumps(record, ensure_ascii=False) + "\n")
                count += 1
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return count
