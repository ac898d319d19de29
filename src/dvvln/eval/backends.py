"""Which LLM backend a run uses: shipped adapters by name, :class:`BackendSpec` (checked
fields, never a secret) and :func:`build_backend`, which builds the backend it names."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from dvvln.env.observations import DEFAULT_OPTION_ORDER
from dvvln.eval.fields import check_field, check_fields, field_types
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


def adapter_option_order(adapter: Optional[str]) -> Optional[str]:
    """The option order an adapter (name or path) was trained on; None without one."""
    path = resolve_adapter(adapter)
    if path is None:
        return None
    from dvvln.llm.adapters import read_adapter_config

    return option_order_of(read_adapter_config(path))


def option_order_of(adapter_config: Optional[dict]) -> Optional[str]:
    """The option order of an adapter's config (the default order where it names none); None without one."""
    if adapter_config is None:
        return None
    return adapter_config.get("option_order", DEFAULT_OPTION_ORDER)


BACKEND_KINDS = ("hf", "vllm", "openai", "openai-chat")
HTTP_KINDS = ("openai", "openai-chat")
AUTOCAST_MODES = {"auto": "auto", "on": True, "off": False}
#: the hf backend's weights (llm.hub) and devices (torch's names)
HF_DTYPES = ("auto", "fp32", "bf16", "fp16", "float32", "bfloat16", "float16")
HF_DEVICE_PATTERN = r"auto|cpu|cuda(:\d+)?|mps"
#: option names that would carry a secret: keys stay in the environment, never in settings or files
SECRET_OPTIONS = ("api_key", "apikey", "password", "secret", "token", "access_token", "auth_token", "hf_token",
                  "authorization")


def is_secret_option(name: str) -> bool:
    """Whether an option name would carry a secret (an API key, a token, a password)."""
    name = str(name).lower()
    return name in SECRET_OPTIONS or name.endswith(("_key", "_secret", "_password", "_token"))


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
        check_fields(self, "backend.")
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
            if key in field_types(BackendSpec):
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
        unknown = [key for key in mapping if key not in field_types(cls)]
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
