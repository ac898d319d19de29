"""Wiring an evaluation from names: data, captions, backend, adapter, selector, extractor."""

from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

from dvvln.agent.entities import EntityExtractor, LexicalEntityExtractor
from dvvln.agent.navigator import CANDIDATE_RULES, Navigator, NavigatorConfig
from dvvln.agent.oracle import verifier_label
from dvvln.agent.prompts import TFV_PROMPT_STYLE
from dvvln.agent.selectors import CANDIDATE_TEMPERATURE, CONTROLLABLE, make_selector
from dvvln.agent.verification import SALIENCE_RULES, MaskedEntityVerifier, TrueFalseVerifier
from dvvln.env import data_root as layout
from dvvln.env.captions import CAPTION_ALIASES, DEFAULT_CAPTION_WORDS, caption_source, check_caption_layout
from dvvln.env.checks import check_episodes
from dvvln.env.datasets import LOADERS, Episode, annotation_file, load_episodes
from dvvln.env.graph import GraphStore
from dvvln.env.objects import BBoxIndex
from dvvln.env.observations import DEFAULT_OPTION_ORDER, ObservationBuilder, check_option_order
from dvvln.eval.backends import BackendSpec, option_order_of
from dvvln.eval.budget import check_budget
from dvvln.eval.fields import check_fields
from dvvln.llm.base import LLMBackend

ENTITY_EXTRACTORS = ("lexical", "spacy", "llm")


@dataclass
class EvalSettings:
    dataset: str = "r2r"
    split: str = "val_seen"
    annotations: Optional[str] = None
    limit: Optional[int] = None
    captions: str = "navgpt-summarized"
    caption_words: Optional[int] = DEFAULT_CAPTION_WORDS
    selector: str = "dual"
    K: int = 4
    P: int = 4
    R: int = 1
    temperature: float = CANDIDATE_TEMPERATURE
    verify_temperature: float = 1.0
    top_p: float = 0.95
    max_new_tokens: int = 40
    #: None follows the model: an adapter's recorded training prompts (dvvln train
    #: writes ``in_context_example`` into its config; older adapters were trained
    #: without the example), and the example for a bare model, which needs it.
    in_context_example: Optional[bool] = None
    seed: int = 0
    batch_episodes: Optional[int] = 8  # lock-step group: finished episodes are saved every few minutes
    entities: str = "lexical"
    #: leave out options back to visited viewpoints (NavEnv); off is the paper's agent
    avoid_revisits: bool = False
    #: which entities MEV masks (agent.verification.SALIENCE_RULES); window is the first design
    mev_salience: str = "window"
    #: the first candidate is the temperature-0 decode (K - 1 sampled); off is the paper's K samples
    greedy_candidate: bool = False
    #: how moves are lettered (env.observations.OPTION_ORDERS); None follows the
    #: adapter's recorded order (left-to-right for adapters that record none)
    option_order: Optional[str] = None
    #: each check's verifier: model (the LLM) or oracle:Q (agent.oracle, right with probability Q)
    tfv: str = "model"
    mev: str = "model"
    #: what verified selectors score: per-action or per-sample (agent.navigator.CANDIDATE_RULES)
    candidates: str = "per-action"
    #: the run's budget (eval.budget): prompt + completion tokens, prices in USD per million
    #: prompt and completion tokens, and USD at those prices; None: no limit, no price
    max_tokens_total: Optional[int] = None
    price_in: Optional[float] = None
    price_out: Optional[float] = None
    max_cost: Optional[float] = None
    #: the LLM backend (a table in a config file)
    backend: BackendSpec = field(default_factory=BackendSpec)
    #: free-form labels recorded with the run
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.backend, dict):
            self.backend = BackendSpec.from_mapping(self.backend)
        elif not isinstance(self.backend, BackendSpec):
            raise ValueError(f"backend must be a BackendSpec or a table, got {self.backend!r}")
        check_fields(self)
        if self.caption_words is not None and self.caption_words < 0:
            raise ValueError(f"--caption-words must be >= 0, got {self.caption_words}")
        self.caption_words = self.caption_words or None  # 0: whole captions, as --caption-words 0
        self.tfv = verifier_label(self.tfv, "--tfv")
        self.mev = verifier_label(self.mev, "--mev")
        for name, value, low in (("K", self.K, 1), ("P", self.P, 1), ("R", self.R, 1),
                                 ("max_new_tokens", self.max_new_tokens, 1), ("limit", self.limit, 1),
                                 ("batch_episodes", self.batch_episodes, 1)):
            if value is not None and value < low:
                raise ValueError(f"--{name.replace('_', '-')} must be >= {low}, got {value}")
        if self.temperature < 0 or self.verify_temperature < 0 or not 0 < self.top_p <= 1:
            raise ValueError("temperatures must be >= 0 and top-p in (0, 1]")
        if self.dataset.lower() not in LOADERS:
            raise ValueError(f"unknown dataset {self.dataset!r}: choose from {', '.join(LOADERS)}")
        check_caption_layout(self.captions)
        if self.entities not in ENTITY_EXTRACTORS:
            raise ValueError(f"unknown entity extractor {self.entities!r}: use {', '.join(ENTITY_EXTRACTORS)}")
        make_selector(self.selector, K=self.K, P=self.P, R=self.R, tfv=self.tfv, mev=self.mev)  # names and pairings
        if self.candidates not in CANDIDATE_RULES:
            raise ValueError(f"unknown candidate rule {self.candidates!r}: choose from {', '.join(CANDIDATE_RULES)}")
        if self.mev_salience not in SALIENCE_RULES:
            raise ValueError(f"unknown MEV salience {self.mev_salience!r}: choose from {', '.join(SALIENCE_RULES)}")
        if self.option_order is not None:
            check_option_order(self.option_order)
        check_budget(self.max_tokens_total, self.price_in, self.price_out, self.max_cost)

    def as_dict(self) -> dict:
        return asdict(self)

    @property
    def verifiers(self) -> str:
        """What verified this run's decisions, as results and reports label it: ``model``,
        or the controlled checks of the selector (e.g. ``tfv=oracle:0.8,mev=oracle:0.8``)."""
        checks = {"tfv": self.selector in ("tfv", "dual"), "mev": self.selector in ("mev", "dual")}
        if self.selector not in CONTROLLABLE:
            return "model"
        parts = [f"{check}={getattr(self, check)}" for check, used in checks.items()
                 if used and getattr(self, check) != "model"]
        return ",".join(parts) or "model"


@dataclass
class EvalData:
    root: Path
    episodes: list[Episode]
    graphs: GraphStore
    observer: ObservationBuilder
    bbox: Optional[BBoxIndex]


def load_eval_data(root: Path, settings: EvalSettings) -> EvalData:
    """The episodes, graphs and observations of a run, every file checked now (the
    annotations, the connectivity of every scan the episodes need, their caption
    files): a bad one is a DataFormatError or FileNotFoundError naming it,
    before anything loads a model or writes a result."""
    episodes = load_episodes(root, settings.dataset, settings.split, settings.annotations)
    if settings.limit is not None:
        episodes = episodes[: settings.limit]
    graphs = GraphStore(layout.connectivity_dir(root))
    observer = ObservationBuilder(caption_source(root, settings.captions),
                                  max_caption_words=settings.caption_words or None,
                                  order=settings.option_order or DEFAULT_OPTION_ORDER)
    check_episodes(episodes, graphs, annotation_file(root, settings.dataset, settings.split, settings.annotations),
                   observer)
    bbox = BBoxIndex(layout.bbox_dir(root)) if settings.dataset.lower() == "reverie" else None
    return EvalData(root, episodes, graphs, observer, bbox)


def make_extractor(name: str, backend: Optional[LLMBackend] = None) -> EntityExtractor:
    """MEV's landmark extractor: ``lexical`` (no dependency), ``spacy`` (noun chunks; the
    ``train`` extra) or ``llm`` (the navigator's own backend, prompted for the landmarks,
    with the lexical extractor where it finds none)."""
    if name == "lexical":
        return LexicalEntityExtractor()
    if name == "spacy":
        from dvvln.train.entities import SpacyEntityExtractor

        return SpacyEntityExtractor()
    if name == "llm":
        if backend is None:
            raise ValueError("the llm entity extractor needs a backend")
        from dvvln.train.entities import LLMEntityExtractor

        return LLMEntityExtractor(backend, fallback=LexicalEntityExtractor())
    raise ValueError(f"unknown entity extractor {name!r}: use {', '.join(ENTITY_EXTRACTORS)}")


def prompt_example_for(backend: LLMBackend, settings: EvalSettings) -> bool:
    """Whether navigation prompts carry the in-context example (see EvalSettings)."""
    if settings.in_context_example is not None:
        return settings.in_context_example
    adapter_config = getattr(backend, "adapter_config", None)
    if adapter_config is None:
        return True
    return bool(adapter_config.get("in_context_example", False))


def option_order_for(backend: LLMBackend, settings: EvalSettings) -> Optional[str]:
    """The order the navigator expects: the settings', else the adapter's; None (any)
    for a bare model or a server whose adapter we cannot see."""
    if settings.option_order is not None:
        return settings.option_order
    return option_order_of(getattr(backend, "adapter_config", None))


def warn_caption_mismatch(adapter: object, adapter_config: Optional[dict], settings: EvalSettings) -> None:
    """Warn when the adapter records the captions its training prompts showed (layout and
    word cut, ``dvvln labels``) and this run's prompts would show others."""
    if not adapter_config or "captions" not in adapter_config or "caption_words" not in adapter_config:
        return
    trained = (CAPTION_ALIASES.get(adapter_config["captions"], adapter_config["captions"]),
               int(adapter_config["caption_words"] or 0))
    used = (CAPTION_ALIASES.get(settings.captions, settings.captions), int(settings.caption_words or 0))
    if trained != used:
        warnings.warn(f"adapter {adapter} was trained on {trained[0]} captions cut to {trained[1] or 'whole'} words, "
                      f"but this run shows {used[0]} captions cut to {used[1] or 'whole'} words: pass "
                      f"--captions {trained[0]} --caption-words {trained[1]} to build its prompts", stacklevel=2)


def check_backend_supports(backend: LLMBackend, settings: EvalSettings) -> None:
    """Fail before any episode when the selector's expected scores need what the
    backend cannot give (e.g. dual-ev over a chat server); a ValueError naming both."""
    require = getattr(backend, "require_scores", None)
    if not callable(require):
        return
    selector = make_selector(settings.selector, K=settings.K, P=settings.P, R=settings.R, tfv=settings.tfv,
                             mev=settings.mev)
    expected = [v for v in selector.verifiers if getattr(v, "expected", False)]
    if expected:
        try:
            require(settings.selector, continuations=any(isinstance(v, MaskedEntityVerifier) for v in expected))
        except RuntimeError as error:
            raise ValueError(str(error)) from None


def make_navigator(backend: LLMBackend, settings: EvalSettings, extractor: Optional[EntityExtractor] = None) -> Navigator:
    check_backend_supports(backend, settings)
    selector = make_selector(settings.selector, K=settings.K, P=settings.P, R=settings.R,
                             temperature=settings.temperature, verify_temperature=settings.verify_temperature,
                             salience=settings.mev_salience, tfv=settings.tfv, mev=settings.mev)
    style = (getattr(backend, "adapter_config", None) or {}).get("tfv_prompt")
    runs_tfv = any(isinstance(v, TrueFalseVerifier) for v in selector.verifiers)
    if runs_tfv and style is not None and style != TFV_PROMPT_STYLE:
        warnings.warn(f"adapter {getattr(backend, 'adapter', '?')} learned the {style!r} TFV prompt, not the current "
                      f"{TFV_PROMPT_STYLE!r} one: its True/False judgements will be off; retrain it on labels "
                      "written by this version (`dvvln labels ... --verifier`)", stacklevel=2)
    warn_caption_mismatch(getattr(backend, "adapter", "?"), getattr(backend, "adapter_config", None), settings)
    config = NavigatorConfig(top_p=settings.top_p, max_new_tokens=settings.max_new_tokens,
                             in_context_example=prompt_example_for(backend, settings), seed=settings.seed,
                             greedy_candidate=settings.greedy_candidate,
                             option_order=option_order_for(backend, settings), candidates=settings.candidates)
    return Navigator(backend, selector, extractor or make_extractor(settings.entities, backend), config)


