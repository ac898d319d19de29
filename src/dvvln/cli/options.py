"""The options shared by the evaluation commands, and the run they resolve to.

The data, agent and backend options of ``eval``, ``ablate``, ``sweep``, ``study
verifiers`` and ``demo`` are declared once, in :data:`SHARED_OPTIONS`, with their
defaults taken from :class:`~dvvln.eval.setup.EvalSettings`, and given to a command by
:func:`evaluation_options`, which also reads ``--config FILE`` (values in the file are
defaults, options given on the command line override them) and hands the command one
validated :class:`Run`.
"""

from __future__ import annotations

import dataclasses
import inspect
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Optional

import typer

from dvvln.agent.navigator import CANDIDATE_RULES
from dvvln.agent.selectors import SELECTOR_NAMES
from dvvln.agent.verification import SALIENCE_RULES
from dvvln.cli.common import DATA_HELP, choices, data_root_or_exit, fail
from dvvln.env.captions import CAPTION_LAYOUTS
from dvvln.env.datasets import LOADERS
from dvvln.env.observations import OPTION_ORDERS
from dvvln.eval.backends import AUTOCAST_MODES, BACKEND_KINDS, adapter_option_order
from dvvln.eval.fields import FIELD_KINDS
from dvvln.eval.setup import ENTITY_EXTRACTORS, EvalSettings


# -- the shared options --------------------------------------------------------------------------

@dataclass(frozen=True)
class SharedOption:
    """One shared option: its parameter name, where its value goes (an EvalSettings
    field, ``backend.<field>`` or ``data``), its type and its typer declaration."""

    name: str
    key: str
    annotation: Any
    option: Any


_DEFAULTS = EvalSettings()


def _shared(name: str, annotation: Any, flags: str, help: str, key: Optional[str] = None,
            metavar: Optional[str] = None) -> SharedOption:
    key = key or name
    if key == "data":
        default = None
    elif key.startswith("backend."):
        default = getattr(_DEFAULTS.backend, key.split(".", 1)[1])
    else:
        default = getattr(_DEFAULTS, key)
    return SharedOption(name, key, annotation, typer.Option(default, *flags.split(), help=help, metavar=metavar))


SHARED_OPTIONS: tuple[SharedOption, ...] = (
    # data
    _shared("data", Optional[Path], "--data", DATA_HELP),
    _shared("annotations", Optional[Path], "--annotations", "Annotation file overriding the split file."),
    _shared("dataset", str, "--dataset", "Dataset.", metavar=choices(LOADERS)),
    _shared("split", str, "--split", "Split name (train, val_seen, val_unseen, ...)."),
    _shared("limit", Optional[int], "--limit", "Only the first N episodes."),
    # agent
    _shared("selector", str, "--selector", "How each step's action is chosen among the K candidates.",
            metavar=choices(SELECTOR_NAMES)),
    _shared("K", int, "--K", "Candidates sampled per step."),
    _shared("P", int, "--P", "Verification samples per candidate (and per masked entity)."),
    _shared("R", int, "--R", "Instruction entities masked per step (MEV); the paper's worked example uses one."),
    _shared("seed", int, "--seed", "Seed of every sampled draw."),
    _shared("temperature", float, "--temperature",
            "Sampling temperature of the K candidates (top-p 0.95); chosen on val_seen, docs/results.md."),
    _shared("verify_temperature", float, "--verify-temperature",
            "Temperature of verification samples (1.0 samples the model's own probability)."),
    _shared("max_new_tokens", int, "--max-new-tokens", "Longest chain of thought sampled per candidate."),
    _shared("captions", str, "--captions", "Caption layout.", metavar=choices(CAPTION_LAYOUTS)),
    _shared("caption_words", int, "--caption-words",
            "Cut option captions to N words (0 = whole); match the adapter's training labels."),
    _shared("batch_episodes", Optional[int], "--batch-episodes", "Episodes advanced in lock step; each finished one is saved at once (default 8; another size can flip rare samples, docs/scaling.md)."),
    _shared("entities", str, "--entities",
            "Entity extractor for MEV: lexical, spacy (noun chunks) or llm (the backend, prompted).",
            metavar=choices(ENTITY_EXTRACTORS)),
    _shared("example", Optional[bool], "--example/--no-example",
            "Include the in-context example in navigation prompts (default: as the adapter was trained; with no "
            "adapter, yes).", key="in_context_example"),
    _shared("avoid_revisits", bool, "--avoid-revisits/--allow-revisits",
            "Leave out options back to viewpoints the episode already visited (not the paper's agent; counted as "
            "excluded_options in metrics.json)."),
    _shared("mev_salience", str, "--mev-salience",
            "Entities MEV masks: window (slides with the step) or predicted (the candidates' predicted landmarks).",
            metavar=choices(SALIENCE_RULES)),
    _shared("greedy_candidate", bool, "--greedy-candidate/--sampled-candidates",
            "Make the first of the K candidates the temperature-0 decode (K - 1 sampled); the paper samples all K."),
    _shared("option_order", Optional[str], "--option-order",
            "How moves are lettered: left-to-right, straight-first or shuffled (default: the order the adapter was trained "
            "on, recorded in its config; left-to-right without one).", metavar=choices(OPTION_ORDERS)),
    _shared("tfv", str, "--tfv", "TFV's verifier: model (the LLM) or oracle:Q, a controlled verifier right with "
            "probability Q against the teacher action (runs are labelled as such).", metavar="[model|oracle:Q]"),
    _shared("mev", str, "--mev", "MEV's verifier: model or oracle:Q (as --tfv).", metavar="[model|oracle:Q]"),
    _shared("candidates", str, "--candidates", "What verification scores: per-action (each distinct action once) "
            "or per-sample (every sample, the paper's argmax over k).", metavar=choices(CANDIDATE_RULES)),
    # backend
    _shared("backend", str, "--backend", "hf (local transformers), vllm (in-process vLLM: pip install 'dvvln[vllm]') or "
            "openai (any OpenAI-compatible /v1/completions server, e.g. vllm serve) or openai-chat (any "
            "/v1/chat/completions server).", key="backend.kind",
            metavar=choices(BACKEND_KINDS)),
    _shared("model", Optional[str], "--model", "Model directory or GGUF file (default: the embedded "
            "SmolLM2-135M); the model name for --backend openai.", key="backend.model"),
    _shared("adapter", str, "--adapter", "Shipped adapter name (world, r2r), an adapter directory from dvvln "
            "train, or none; with --backend openai, the adapter the server serves merged (its prompt settings "
            "apply).", key="backend.adapter"),
    _shared("base_url", Optional[str], "--base-url", "Server URL for --backend openai, e.g. "
            "http://127.0.0.1:8000/v1 (its API key only from $DVVLN_API_KEY or $OPENAI_API_KEY).",
            key="backend.base_url"),
    _shared("api_key_env", Optional[str], "--api-key-env", "Environment variable holding the server's API key "
            "(default: $DVVLN_API_KEY, else $OPENAI_API_KEY).", key="backend.api_key_env", metavar="VAR"),
    _shared("cache", Optional[str], "--cache", "openai-chat: request cache folder (default: .dvvln-cache beside "
            "the run folder); a rerun sends no request it already paid for.", key="backend.cache", metavar="DIR"),
    _shared("use_cache", bool, "--use-cache/--no-cache", "openai-chat: read and write the request cache.",
            key="backend.use_cache"),
    _shared("threads", Optional[int], "--threads", "CPU threads for the local backend.", key="backend.threads"),
    _shared("autocast", str, "--autocast", "hf backend: bf16 autocast over fp32 weights, auto (on CPUs with "
            "native bf16), on or off; results differ between the two (metrics.json records the numerics).",
            key="backend.autocast", metavar=choices(AUTOCAST_MODES)),
    _shared("device", str, "--device", "hf backend: auto, cpu or cuda.", key="backend.device"),
    _shared("dtype", str, "--dtype", "Weights: auto (fp32 on CPU, bf16 on a bf16-capable GPU), fp32 or bf16 "
            "(hf); vLLM's dtype names with --backend vllm.", key="backend.dtype"),
    _shared("concurrency", Optional[int], "--concurrency", "openai, openai-chat: requests in flight at once "
            "(default 4); the results do not depend on it.", key="backend.concurrency"),
    # budget (eval.budget; docs/llm.md)
    _shared("max_tokens_total", Optional[int], "--max-tokens-total", "Stop at an episode boundary before the "
            "run's prompt + completion tokens would pass N (exit 75); cached answers are free."),
    _shared("price_in", Optional[float], "--price-in", "USD per million prompt tokens (metrics.json reports "
            "cost_usd).", metavar="USD"),
    _shared("price_out", Optional[float], "--price-out", "USD per million completion tokens.", metavar="USD"),
    _shared("max_cost", Optional[float], "--max-cost", "Stop at an episode boundary before the run would pass "
            "USD at --price-in/--price-out (exit 75); raise it and rerun to continue.", metavar="USD"),
)
SHARED_NAMES = tuple(o.name for o in SHARED_OPTIONS)
CONFIG_HELP = ("TOML file whose values are the defaults of this command's options (options given here override "
               "them): EvalSettings fields at the top (K = 4, selector = \"dual\", data = \"...\"), a table named "
               "backend (kind, model, adapter, base_url, threads, autocast, device, dtype, cache, use_cache, api_key_env, "
               "concurrency) and one named after the "
               "command (eval, ablate, sweep, study-verifiers) for its own options; a run's OUT/config.toml is one.")


# -- settings and runs ---------------------------------------------------------------------------

def settings_from(values: Mapping[str, Any]) -> EvalSettings:
    """EvalSettings from a mapping of its fields (``backend`` a table); an unset option
    order is the one the adapter was trained on. Raises ValueError or FileNotFoundError."""
    settings = EvalSettings(**values)
    if settings.option_order is None:
        order = adapter_option_order(settings.backend.adapter)
        if order is not None:
            settings = dataclasses.replace(settings, option_order=order)
    return settings


@dataclass
class Run:
    """What an evaluation command runs: its validated settings, the data root option,
    the config file read, and (after :meth:`load`) the data root used."""

    command: Optional[str]
    settings: EvalSettings
    data: Optional[Path] = None
    config: Optional[Path] = None
    root: Optional[Path] = None
    #: the parameters given on the command line (or the environment), by name
    given: frozenset = frozenset()
    #: the command's run folder (--out), when it has one
    out: Optional[Path] = None

    def derive(self, **changes) -> EvalSettings:
        """The settings with ``changes`` (e.g. one ablation mode), validated."""
        try:
            return dataclasses.replace(self.settings, **changes)
        except ValueError as error:
            fail(error)

    def load(self):
        """The episodes, graphs and observations, or a clean exit."""
        from dvvln.env.errors import DataFormatError
        from dvvln.eval.setup import load_eval_data

        self.root = data_root_or_exit(self.data)
        try:
            return load_eval_data(self.root, self.settings)
        except (FileNotFoundError, DataFormatError, ValueError) as error:
            fail(error)

    def record(self, folder: Path, settings: Optional[EvalSettings] = None,
               command_values: Optional[Mapping[str, Any]] = None, command: Optional[str] = None) -> Path:
        """Write FOLDER/config.toml: the data root, ``settings`` (default this run's) and,
        with ``command_values``, the options of ``command`` (default this run's)."""
        from dvvln.eval.config import write_config

        return write_config(folder, settings or self.settings, self.root or self.data,
                            (command or self.command) if command_values is not None else None, command_values)

    def backend(self):
        """The backend of the settings (loaded now), or a clean exit."""
        from dvvln.eval.backends import build_backend
        from dvvln.eval.setup import check_backend_supports
        from dvvln.llm.openai_compat import BackendError

        try:
            backend = build_backend(self.settings.backend)
            check_backend_supports(backend, self.settings)
        except (FileNotFoundError, ValueError, ImportError, BackendError) as error:
            fail(error)
        return backend


#: where a parameter's value came from (click's Context.get_parameter_source), when it was given
GIVEN_SOURCES = ("COMMANDLINE", "ENVIRONMENT", "PROMPT")


def _given(ctx: typer.Context, name: str) -> bool:
    # by name: typer carries its own copy of click, whose ParameterSource is not click's
    source = ctx.get_parameter_source(name)
    return source is not None and source.name in GIVEN_SOURCES


def _nest(flat: Mapping[str, Any]) -> dict:
    """{"K": 4, "backend.kind": "hf"} -> {"K": 4, "backend": {"kind": "hf"}}."""
    out: dict = {}
    for key, value in flat.items():
        if key.startswith("backend."):
            out.setdefault("backend", {})[key.split(".", 1)[1]] = value
        else:
            out[key] = value
    return out


def resolve_run(ctx: typer.Context, command: Optional[str], shared: Mapping[str, Any], own: dict,
                config: Optional[Path], into: Optional[Mapping[str, str]] = None,
                fixed: Optional[Mapping[str, Any]] = None, own_types: Optional[Mapping[str, Any]] = None) -> Run:
    """Merge the config file (defaults), the options given on the command line (which
    override it), ``into`` (own options that are settings) and ``fixed`` values into one
    validated Run; ``own`` takes the file's values for the command's own options."""
    from dvvln.eval.config import ConfigError, read_config

    options = {o.name: o for o in SHARED_OPTIONS}
    into, fixed, own_types = into or {}, fixed or {}, own_types or {}
    file = None
    if config is not None:
        try:
            file = read_config(config, command, [name for name in own if name != "out"])
        except ConfigError as error:
            fail(error)
        for name, value in file.command.items():
            if not _given(ctx, name):
                own[name] = _coerce(value, own_types.get(name), f"{file.path}: {command}.{name}")
    from_file = _flatten(file.settings) if file else {}
    cli = {}
    for name, value in shared.items():
        if _given(ctx, name) or options[name].key not in from_file:
            cli[options[name].key] = str(value) if name == "annotations" and value is not None else value
    cli.update({key: own[name] for name, key in into.items()})
    cli.update(fixed)
    data = cli.pop("data", None)
    if data is None and file is not None and file.data is not None:
        data = Path(file.data)
    try:
        settings = settings_from(_nest({**from_file, **cli}))
    except (ValueError, FileNotFoundError) as error:
        if file is not None and _valid(cli):
            fail(f"{file.path}: {error}")  # the file's values are at fault
        fail(error)
    out = own.get("out")
    settings = with_default_cache(settings, Path(out) if out is not None else None)
    return Run(command, settings, data, config, given=frozenset(name for name in ctx.params if _given(ctx, name)),
               out=Path(out) if out is not None else None)


def with_default_cache(settings: EvalSettings, out: Optional[Path]) -> EvalSettings:
    """An openai-chat run's request cache: the folder given, else ``.dvvln-cache`` beside
    the run folder ``out`` (shared by the runs there), else none."""
    spec = settings.backend
    if spec.kind != "openai-chat" or not spec.use_cache or spec.cache is not None or out is None:
        return settings
    folder = Path(out).expanduser().resolve().parent / ".dvvln-cache"
    return dataclasses.replace(settings, backend=dataclasses.replace(spec, cache=str(folder)))


def _coerce(value: Any, annotation: Any, where: str) -> Any:
    """A config file's value for a command's own option of type ``annotation``."""
    args = typing.get_args(annotation)
    if type(None) in args:
        if value is None:
            return None
        annotation = next(a for a in args if a is not type(None))
    if annotation is Path:
        annotation, convert = str, Path
    else:
        convert = None
    if annotation is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if annotation in (str, int, float, bool) and (
            not isinstance(value, annotation) or (annotation is int and isinstance(value, bool))):
        fail(f"{where} must be {FIELD_KINDS[annotation]}, got {value!r}")
    return convert(value) if convert else value


def _flatten(settings: Mapping[str, Any]) -> dict:
    flat = {k: v for k, v in settings.items() if k != "backend"}
    flat.update({f"backend.{k}": v for k, v in (settings.get("backend") or {}).items()})
    return flat


def _valid(flat: Mapping[str, Any]) -> bool:
    try:
        settings_from(_nest({k: v for k, v in flat.items() if k != "data"}))
    except (ValueError, FileNotFoundError):
        return False
    return True


def evaluation_options(command: Optional[str], *, exclude: Iterable[str] = (), into: Mapping[str, str] = (),
                       fixed: Optional[Mapping[str, Any]] = None) -> Callable:
    """Give a command the shared options (all but ``exclude``) and, when ``command``
    names its config table (eval.config.COMMAND_TABLES), ``--config FILE``.

    The decorated function's first parameter receives the :class:`Run`; its other
    parameters are its own options, with the config file's ``[command]`` table as
    their defaults. ``into`` maps own options to settings keys (``{"seed": "seed"}``),
    ``fixed`` sets settings keys outright."""
    exclude = set(exclude)
    unknown = exclude - set(SHARED_NAMES)
    if unknown:
        raise ValueError(f"not shared options: {', '.join(sorted(unknown))}")
    into, fixed = dict(into), dict(fixed or {})

    def decorate(func: Callable) -> Callable:
        hints = typing.get_type_hints(func)
        own = list(inspect.signature(func).parameters.values())[1:]
        shared = [o for o in SHARED_OPTIONS if o.name not in exclude]
        clash = {p.name for p in own} & {o.name for o in shared}
        if clash:
            raise ValueError(f"{func.__name__}: own options {sorted(clash)} shadow shared ones: exclude them")
        keyword = inspect.Parameter.KEYWORD_ONLY
        params = [inspect.Parameter("ctx", keyword, annotation=typer.Context)]
        if command is not None:
            params.append(inspect.Parameter("config", keyword, annotation=Optional[Path],
                                            default=typer.Option(None, "--config", help=CONFIG_HELP)))
        params += [p.replace(kind=keyword, annotation=hints.get(p.name, p.annotation)) for p in own]
        params += [inspect.Parameter(o.name, keyword, annotation=o.annotation, default=o.option) for o in shared]
        own_names = [p.name for p in own]
        own_types = {p.name: hints.get(p.name, p.annotation) for p in own}

        def wrapper(ctx: typer.Context, **values):
            config = values.pop("config", None)
            own_values = {name: values.pop(name) for name in own_names}
            run = resolve_run(ctx, command, values, own_values, config, into, fixed, own_types)
            return func(run, **own_values)

        wrapper.__signature__ = inspect.Signature(params)
        wrapper.__annotations__ = {p.name: p.annotation for p in params}
        for name in ("__module__", "__name__", "__qualname__", "__doc__"):
            setattr(wrapper, name, getattr(func, name))
        return wrapper

    return decorate


__all__ = ["SharedOption", "SHARED_OPTIONS", "SHARED_NAMES", "CONFIG_HELP", "settings_from", "Run", "resolve_run",
           "with_default_cache", "evaluation_options"]
