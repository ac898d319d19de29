"""Wiring an evaluation from names: data, captions, backend, adapter, selector, extractor."""

from __future__ import annotations

import functools
import numbers
import re
import typing
import warnings
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Optional

from dvvln.agent.entities import EntityExtractor, LexicalEntityExtractor
from dvvln.agent.navigator import CANDIDATE_RULES, Navigator, NavigatorConfig
from dvvln.agent.oracle import verifier_label
from dvvln.agent.prompts import TFV_PROMPT_STYLE
from dvvln.agent.selectors import CANDIDATE_TEMPERATURE, CONTROLLABLE, make_selector
from dvvln.agent.verification import SALIENCE_RULES, MaskedEntityVerifier, TrueFalseVerifier
from dvvln.env import data_root as layout
from dvvln.env.captions import DEFAULT_CAPTION_WORDS, NavGPTObjects, caption_source, check_caption_layout
from dvvln.env.checks import check_episodes
from dvvln.env.datasets import LOADERS, Episode, annotation_file, load_episodes
from dvvln.env.graph import GraphStore
from dvvln.env.objects import BBoxIndex
from dvvln.env.observations import DEFAULT_OPTION_ORDER, ObservationBuilder, check_option_order
from dvvln.eval.budget import check_budget
from dvvln.llm.base import LLMBackend

ADAPTERS_DIR = Path(__file__).resolve().parent.parent / "adapters"


def _is_adapter_dir(path: Path) -> bool:
    return (path / "adapter_config.json").is_file() or (path / "dvvln_adapter.json").is_file()


def shipped_adapters() -> list[str]:
    if not ADAPTERS_DIR.is_dir():
        return []
    return sorted(p.name for p in ADAPTERS_DIR.iterdir() if _is_adapter_dir(p))


def resolve_adapter(name_or_path: Optional[str]) -> Optional[Path]:
    """An adapter directory, a shipped adapter name (``world``), or none (``none``/None).

    A directory counts only if it holds an adapter config, so a synthetic world built
    at ``./world`` does not shadow the shipped ``world`` adapter."""
    if name_or_path is None or str(name_or_path).lower() in ("", "none"):
        return None
    candidate = Path(name_or_path).expanduser()
    if candidate.is_dir() and _is_adapter_dir(candidate):
        return candidate
    shipped = ADAPTERS_DIR / str(name_or_path)
    if _is_adapter_dir(shipped):
        return shipped
    if candidate.is_dir():
        raise FileNotFoundError(f"{candidate} has no adapter_config.json (or dvvln_adapter.json): not an adapter directory")
    raise FileNotFoundError(
        f"adapter {name_or_path!r} is neither a directory nor a shipped adapter "
        f"(shipped: {', '.join(shipped_adapters()) or 'none'})"
    )


ENTITY_EXTRACTORS = ("lexical", "spacy", "llm")
BACKEND_KINDS = ("hf", "vllm", "openai", "openai-chat")
HTTP_KINDS = ("openai", "openai-chat")
AUTOCAST_MODES = {"auto": "auto", "on": True, "off": False}
#: the hf backend's weights (llm.hub) and devices (torch's names)
HF_DTYPES = ("auto", "fp32", "bf16", "fp16", "float32", "bfloat16", "float16")
HF_DEVICE_PATTERN = r"auto|cpu|cuda(:\d+)?|mps"
#: option names that would carry a secret: keys stay in the environment, never in settings or files
SECRET_OPTIONS = ("api_key", "apikey", "password", "secret", "token", "access_token", "auth_token", "hf_token",
                  "authorization")
_KINDS = {bool: "true or false", int: "an integer", float: "a number", str: "a string", dict: "a table"}


def is_secret_option(name: str) -> bool:
    """Whether an option name would carry a secret (an API key, a token, a password)."""
    name = str(name).lower()
    return name in SECRET_OPTIONS or name.endswith(("_key", "_secret", "_password", "_token"))


@functools.lru_cache(maxsize=None)
def _field_types(cls) -> dict:
    hints = typing.get_type_hints(cls)
    out = {}
    for f in fields(cls):
        hint, optional = hints[f.name], False
        if type(None) in typing.get_args(hint):
            optional, hint = True, next(a for a in typing.get_args(hint) if a is not type(None))
        out[f.name] = (hint, optional)
    return out


def check_field(cls, name: str, value, prefix: str = ""):
    """``value`` as field ``name`` of dataclass ``cls`` takes it (an int where a float
    goes becomes a float), or a ValueError naming the field (``prefix`` + name)."""
    types = _field_types(cls)
    if name not in types:
        raise ValueError(f"unknown key {prefix + name!r} (known: {', '.join(prefix + k for k in types)})")
    hint, optional = types[name]
    if value is None:
        if optional or hint not in _KINDS:
            return value
        raise ValueError(f"{prefix}{name} must be {_KINDS[hint]}, got None")
    if hint not in _KINDS:
        return value
    if hint in (int, float):
        if isinstance(value, numbers.Integral) and not isinstance(value, bool):  # numpy integers too
            return hint(value)
        if hint is float and isinstance(value, numbers.Real) and not isinstance(value, bool):
            return float(value)
    elif isinstance(value, hint):
        return value
    raise ValueError(f"{prefix}{name} must be {_KINDS[hint]}, got {value!r}")


def _check_fields(obj, prefix: str = "") -> None:
    for f in fields(obj):
        setattr(obj, f.name, check_field(type(obj), f.name, getattr(obj, f.name), prefix))


@dataclass
class BackendSpec:
    """Which LLM backend a run uses and how it is built (:func:`build_backend`):
    ``hf`` (local transformers, default the embedded SmolLM2), ``vllm`` (in-process
    vLLM, optional extra), ``openai`` (any OpenAI-compatible ``/v1/completions``
    server) or ``openai-chat`` (any ``/v1/chat/completions`` server). It holds no
    secret: the HTTP backends read their key from the variable ``api_key_env`` names,
    else $DVVLN_API_KEY or $OPENAI_API_KEY."""

    kind: str = "hf"
    #: model directory or GGUF file (None: the embedded model); the served model id for openai
    model: Optional[str] = None
    #: shipped adapter name, adapter directory or none; with openai, what the server serves merged
    adapter: str = "none"
    base_url: Optional[str] = None
    threads: Optional[int] = None
    #: hf only: bf16 autocast over fp32 weights, auto (on CPUs with native bf16), on or off
    autocast: str = "auto"
    #: hf only: auto, cpu or cuda
    device: str = "auto"
    #: hf (auto, fp32, bf16) and vllm (its dtype names)
    dtype: str = "auto"
    #: further keyword arguments of the backend class (Python API, e.g. vLLM's max_model_len)
    options: dict = field(default_factory=dict)
    #: openai-chat: the request cache folder (llm.request_cache; None: none, or from the
    #: command line the folder .dvvln-cache beside the run folder) and whether to use it
    cache: Optional[str] = None
    use_cache: bool = True
    #: openai and openai-chat: the environment variable holding the API key (its name, never the key)
    api_key_env: Optional[str] = None
    #: openai and openai-chat: requests in flight at once (None: the backend's default, 4)
    concurrency: Optional[int] = None

    def __post_init__(self) -> None:
        if self.adapter is None or self.adapter == "":
            self.adapter = "none"
        if isinstance(self.autocast, bool):
            self.autocast = "on" if self.autocast else "off"
        _check_fields(self, "backend.")
        self.autocast = self.autocast.lower()
        if self.kind not in BACKEND_KINDS:
            raise ValueError(f"unknown backend {self.kind!r}: use hf, vllm or openai")
        if self.autocast not in AUTOCAST_MODES:
            raise ValueError(f"--autocast must be auto, on or off, not {self.autocast!r}")
        for name, value, kinds in (("autocast", self.autocast, ("hf",)), ("device", self.device, ("hf",)),
                                   ("dtype", self.dtype, ("hf", "vllm"))):
            if value != "auto" and self.kind not in kinds:
                raise ValueError(f"--{name} applies to --backend {' or '.join(kinds)}, not {self.kind}")
        if self.kind == "hf" and self.dtype.lower() not in HF_DTYPES:
            raise ValueError(f"unknown dtype {self.dtype!r} for --backend hf: choose from {', '.join(HF_DTYPES)}")
        if self.kind == "hf" and not re.fullmatch(HF_DEVICE_PATTERN, self.device):
            raise ValueError(f"unknown device {self.device!r}: use auto, cpu, cuda, cuda:N or mps")
        for name, value in (("threads", self.threads), ("concurrency", self.concurrency)):
            if value is not None and value < 1:
                raise ValueError(f"--{name} must be >= 1, got {value}")
        if self.concurrency is not None and self.kind not in HTTP_KINDS:
            raise ValueError(f"--concurrency applies to --backend openai or openai-chat, not {self.kind}")
        if self.kind in HTTP_KINDS and not self.base_url:
            raise ValueError(f"the {self.kind} backend needs --base-url (e.g. http://127.0.0.1:8000/v1)")
        if self.api_key_env is not None and self.kind not in HTTP_KINDS:
            raise ValueError(f"--api-key-env applies to --backend openai or openai-chat, not {self.kind}")
        if self.api_key_env is not None and not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", self.api_key_env):
            raise ValueError("--api-key-env takes the name of an environment variable (e.g. OPENAI_API_KEY)")
        if self.cache is not None and self.kind != "openai-chat":
            raise ValueError(f"--cache applies to --backend openai-chat, not {self.kind}")
        for key in self.options:
            if not isinstance(key, str):
                raise ValueError(f"backend.options: keys must be strings, got {key!r}")
            if is_secret_option(key):
                raise ValueError(f"backend.options.{key}: secrets are never settings; the openai backend reads its "
                                 "key from $DVVLN_API_KEY or $OPENAI_API_KEY")
            if key in _field_types(BackendSpec):
                raise ValueError(f"backend.options.{key}: set the backend's {key} field instead")

    @classmethod
    def of(cls, kind: str = "hf", model: Optional[str] = None, adapter: Optional[str] = None,
           base_url: Optional[str] = None, threads: Optional[int] = None, **options) -> "BackendSpec":
        """From keyword arguments: ``autocast``, ``device``, ``dtype``, ``cache``, ``use_cache``,
        ``api_key_env`` and ``concurrency`` among ``options`` fill the spec's fields, the rest go to the
        backend class."""
        typed = {name: options.pop(name) for name in ("autocast", "device", "dtype", "cache", "use_cache",
                                                      "api_key_env", "concurrency") if name in options}
        return cls(kind, model, adapter, base_url, threads, options=options, **typed)

    @classmethod
    def from_mapping(cls, mapping: dict) -> "BackendSpec":
        """From a table (a config file's [backend]); unknown keys are errors naming them."""
        unknown = [key for key in mapping if key not in _field_types(cls)]
        if unknown:
            check_field(cls, unknown[0], None, "backend.")  # raises, naming the key
        return cls(**mapping)

    def backend_kwargs(self) -> dict:
        """The backend class's keyword arguments besides model, adapter, base_url and threads."""
        kwargs = {}
        if self.autocast != "auto":
            kwargs["autocast"] = AUTOCAST_MODES[self.autocast]
        for name in ("device", "dtype"):
            if getattr(self, name) != "auto":
                kwargs[name] = getattr(self, name)
        if self.concurrency is not None:
            kwargs["concurrency"] = self.concurrency
        kwargs.update(self.options)
        return kwargs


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
        _check_fields(self)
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
    annotations, the connectivity of every scan the episodes need, their caption and
    object files): a bad one is a DataFormatError or FileNotFoundError naming it,
    before anything loads a model or writes a result."""
    episodes = load_episodes(root, settings.dataset, settings.split, settings.annotations)
    if settings.limit is not None:
        episodes = episodes[: settings.limit]
    graphs = GraphStore(layout.connectivity_dir(root))
    observer = ObservationBuilder(caption_source(root, settings.captions), NavGPTObjects(root),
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


def adapter_option_order(adapter: Optional[str]) -> Optional[str]:
    """The option order an adapter (name or path) was trained on; None without one."""
    path = resolve_adapter(adapter)
    if path is None:
        return None
    from dvvln.llm.adapters import read_adapter_config

    return _option_order_of(read_adapter_config(path))


def _option_order_of(adapter_config: Optional[dict]) -> Optional[str]:
    if adapter_config is None:
        return None
    return adapter_config.get("option_order", DEFAULT_OPTION_ORDER)


def option_order_for(backend: LLMBackend, settings: EvalSettings) -> Optional[str]:
    """The order the navigator expects: the settings', else the adapter's; None (any)
    for a bare model or a server whose adapter we cannot see."""
    if settings.option_order is not None:
        return settings.option_order
    return _option_order_of(getattr(backend, "adapter_config", None))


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
    config = NavigatorConfig(top_p=settings.top_p, max_new_tokens=settings.max_new_tokens,
                             in_context_example=prompt_example_for(backend, settings), seed=settings.seed,
                             greedy_candidate=settings.greedy_candidate,
                             option_order=option_order_for(backend, settings), candidates=settings.candidates)
    return Navigator(backend, selector, extractor or make_extractor(settings.entities, backend), config)


def build_backend(spec: BackendSpec) -> LLMBackend:
    """The backend a spec names. With ``openai`` or ``openai-chat`` an adapter names what
    the server serves merged: only its prompt settings are used."""
    adapter_path = resolve_adapter(spec.adapter)
    options = spec.backend_kwargs()
    if spec.kind == "hf":
        from dvvln.llm.hf import HFBackend

        return HFBackend(spec.model or "embedded", adapter=adapter_path, threads=spec.threads, **options)
    if spec.kind == "openai":
        from dvvln.llm.openai_compat import OpenAICompatBackend

        return OpenAICompatBackend(base_url=spec.base_url, model=spec.model or "default", adapter=adapter_path,
                                   api_key_env=spec.api_key_env, **options)
    if spec.kind == "openai-chat":
        from dvvln.agent.prompts import chat_messages
        from dvvln.llm.openai_chat import OpenAIChatBackend

        return OpenAIChatBackend(base_url=spec.base_url, model=spec.model or "default", messages=chat_messages,
                                 api_key_env=spec.api_key_env, cache=spec.cache if spec.use_cache else None,
                                 adapter=adapter_path, **options)
    from dvvln.llm.vllm_backend import VLLMBackend

    return VLLMBackend(spec.model if (spec.model or adapter_path) else "embedded", adapter=adapter_path, **options)


def make_backend(kind: str = "hf", model: Optional[str] = None, adapter: Optional[str] = None,
                 base_url: Optional[str] = None, threads: Optional[int] = None, **options) -> LLMBackend:
    """:func:`build_backend` of :meth:`BackendSpec.of` the same arguments."""
    return build_backend(BackendSpec.of(kind, model, adapter, base_url, threads, **options))
