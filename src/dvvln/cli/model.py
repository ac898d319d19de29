"""`dvvln model ...` (what is loaded, quick generation and scoring checks) and
`dvvln caption` (panorama views -> NavCoT 36-view captions)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from dvvln.cli.common import fail
from dvvln.eval.backends import AUTOCAST_MODES

ModelOpt = typer.Option(
    None,
    "--model",
    help="Model directory (safetensors), .gguf file or 'embedded' (default: the adapter's "
    "base model, else the embedded SmolLM2-135M-Instruct).",
)
AdapterOpt = typer.Option(None, "--adapter", help="Adapter directory (normbias or LoRA) to apply.")
DtypeOpt = typer.Option("auto", "--dtype", help="auto, fp32 or bf16 weights.")
DeviceOpt = typer.Option("auto", "--device", help="auto, cpu or cuda.")
ThreadsOpt = typer.Option(None, "--threads", help="CPU threads for torch (default: torch's choice).")
AutocastOpt = typer.Option(
    "auto", "--autocast", help="bf16 autocast over fp32 weights: auto (on CPUs with native bf16), on or off."
)


def parse_autocast(value: str) -> bool | str:
    """'auto' | 'on' | 'off' -> the HFBackend autocast argument (else a one-line error)."""
    if value.lower() not in AUTOCAST_MODES:
        fail(f"--autocast must be auto, on or off, not {value!r}")
    return AUTOCAST_MODES[value.lower()]


def check_generation(n: int = 1, temperature: float = 0.0, top_p: float = 1.0, max_new_tokens: int = 1) -> None:
    """Sampling options in range, or a one-line error before any model loads."""
    for name, value in (("--n", n), ("--max-new-tokens", max_new_tokens)):
        if value < 1:
            fail(f"{name} must be >= 1, got {value}")
    if temperature < 0:
        fail(f"--temperature must be >= 0, got {temperature}")
    if not 0 < top_p <= 1:
        fail(f"--top-p must be in (0, 1], got {top_p}")


def _fail(error: Exception) -> None:
    fail(error)


def _backend(model, adapter, dtype, device, threads, autocast="auto"):
    from dvvln.llm.hf import HFBackend
    from dvvln.llm.hub import ModelLoadError

    if model is None and adapter is None:
        model = "embedded"
    try:
        return HFBackend(model, adapter=adapter, device=device, dtype=dtype, threads=threads, autocast=autocast)
    except (ModelLoadError, FileNotFoundError, ValueError, OSError) as error:
        _fail(error)


def info(
    model: Optional[str] = ModelOpt,
    adapter: Optional[Path] = AdapterOpt,
    dtype: str = DtypeOpt,
    device: str = DeviceOpt,
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Show what is loaded and from where: source, cache, parameters, dtype, adapter."""
    from dvvln.llm import normbias
    from dvvln.llm.embedded import embedded_cache_dir, embedded_gguf_path, read_cache_record
    from dvvln.llm.hub import is_embedded_name

    backend = _backend(model, adapter, dtype, device, None)
    data = backend.info()
    if is_embedded_name(model) and (adapter is None or backend.adapter_config.get("base_model") in (None, "embedded")):
        try:
            data["source_gguf"] = str(embedded_gguf_path())
        except Exception as error:  # the package may be missing when a cache exists
            data["source_gguf"] = f"unavailable ({error})"
        data["cache_dir"] = str(embedded_cache_dir())
        record = read_cache_record()
        if record:
            data["cache_built_with_transformers"] = record.get("transformers")
    if adapter is not None:
        names = set(normbias.parameter_names(backend.model))
        params = dict(backend.model.named_parameters())
        if data.get("adapter_method") == "normbias":
            data["trainable_bias_norm_parameters"] = int(sum(params[n].numel() for n in names if n in params))
        for key in ("trainable_parameters", "steps", "task", "created"):
            if key in backend.adapter_config:
                data[f"adapter_{key}"] = backend.adapter_config[key]
    if as_json:
        typer.echo(json.dumps(data, indent=2))
        return
    width = max(len(k) for k in data)
    for key, value in data.items():
        typer.echo(f"{key:<{width}}  {value}")


def generate(
    prompt: list[str] = typer.Option(..., "--prompt", help="Prompt text (repeat for a batch)."),
    model: Optional[str] = ModelOpt,
    adapter: Optional[Path] = AdapterOpt,
    n: int = typer.Option(1, "--n", help="Samples per prompt."),
    temperature: float = typer.Option(0.0, "--temperature", help="0 = greedy."),
    top_p: float = typer.Option(1.0, "--top-p", help="Nucleus sampling mass."),
    max_new_tokens: int = typer.Option(64, "--max-new-tokens", help="Generation length limit."),
    stop: list[str] = typer.Option([], "--stop", help="Stop string (repeatable); text is cut before it."),
    seed: int = typer.Option(0, "--seed", help="Sampling seed: same seed, same texts."),
    chat: bool = typer.Option(False, "--chat", help="Wrap each prompt in the model's chat template."),
    dtype: str = DtypeOpt,
    device: str = DeviceOpt,
    threads: Optional[int] = ThreadsOpt,
    autocast: str = AutocastOpt,
    as_json: bool = typer.Option(False, "--json", help="Print JSON: texts and token usage."),
) -> None:
    """Generate completions for quick checks of a model or adapter."""
    check_generation(n, temperature, top_p, max_new_tokens)
    backend = _backend(model, adapter, dtype, device, threads, parse_autocast(autocast))
    prompts = [backend.chat_prompt(p) for p in prompt] if chat else list(prompt)
    try:
        texts = backend.generate(prompts, n=n, temperature=temperature, top_p=top_p,
                                 max_new_tokens=max_new_tokens, stop=stop, seed=seed)
    except ValueError as error:
        _fail(error)
    if as_json:
        typer.echo(json.dumps({"texts": texts, "usage": backend.usage.as_dict()}, indent=2))
        return
    for index, samples in enumerate(texts):
        for j, text in enumerate(samples):
            typer.echo(f"[{index}.{j}] {text}")
    usage = backend.usage
    typer.echo(
        f"-- {usage.prompt_tokens} prompt tokens, {usage.generated_tokens} generated, "
        f"{usage.seconds:.2f} s", err=True
    )


def score(
    prompt: str = typer.Option(..., "--prompt", help="Context text."),
    option: list[str] = typer.Option(..., "--option", help="Continuation to score (repeatable)."),
    model: Optional[str] = ModelOpt,
    adapter: Optional[Path] = AdapterOpt,
    chat: bool = typer.Option(False, "--chat", help="Wrap the prompt in the model's chat template."),
    dtype: str = DtypeOpt,
    device: str = DeviceOpt,
    threads: Optional[int] = ThreadsOpt,
    autocast: str = AutocastOpt,
) -> None:
    """Log-probability of each option after the prompt, and probabilities normalised over them."""
    backend = _backend(model, adapter, dtype, device, threads, parse_autocast(autocast))
    context = backend.chat_prompt(prompt) if chat else prompt
    try:
        logprobs = backend.score([context] * len(option), list(option))
        probs = backend.score_choices(context, list(option))
    except ValueError as error:
        _fail(error)
    for text, lp, p in zip(option, logprobs, probs):
        typer.echo(f"{lp:10.4f}  {p:7.4f}  {text!r}")


def build_cache(force: bool = typer.Option(False, "--force", help="Rebuild even if the cache is current.")) -> None:
    """Convert the embedded GGUF to a cached safetensors copy (done on first use anyway)."""
    from dvvln.llm.embedded import build_embedded_cache
    from dvvln.llm.hub import ModelLoadError

    try:
        path = build_embedded_cache(force=force)
    except ModelLoadError as error:
        _fail(error)
    typer.echo(str(path))


def merge(
    adapter: str = typer.Option(..., "--adapter", help="Shipped adapter name (world, r2r) or adapter directory."),
    out: Path = typer.Option(..., "--out", help="Output directory for the merged safetensors checkpoint."),
    model: Optional[str] = ModelOpt,
) -> None:
    """Merge an adapter into its base model as one plain checkpoint, for engines that
    load only whole models (`vllm serve OUT`, SGLang, llama.cpp's converter)."""
    from dvvln.eval.backends import resolve_adapter
    from dvvln.llm.hub import ModelLoadError
    from dvvln.llm.loading import export_merged_model

    try:
        path = export_merged_model(model, resolve_adapter(adapter), out)
    except (ModelLoadError, FileNotFoundError, ValueError, OSError) as error:
        _fail(error)
    typer.echo(str(path))


def average(
    adapter: list[str] = typer.Option(..., "--adapter", help="Adapter to average (shipped name or directory); "
                                      "repeat, at least twice."),
    out: Path = typer.Option(..., "--out", help="Output adapter directory (written atomically)."),
    weight: list[float] = typer.Option([], "--weight", help="Weight of each --adapter, in order (default: "
                                       "equal); scaled to sum to 1."),
) -> None:
    """Average adapters of one base model and method (normbias or full) tensor by
    tensor: a model soup of runs, or the mean of one run's checkpoints."""
    from dvvln.eval.backends import resolve_adapter
    from dvvln.llm.averaging import average_adapters
    from dvvln.llm.hub import ModelLoadError

    try:
        resolved = [resolve_adapter(a) for a in adapter]
        if None in resolved:
            raise ValueError("--adapter none names no adapter: average adapter directories or shipped names")
        path = average_adapters(resolved, out, weight or None)
    except (ModelLoadError, FileNotFoundError, ValueError, OSError) as error:
        _fail(error)
    typer.echo(str(path))


def caption(
    images: Path = typer.Option(..., "--images", help="Folder of view images named <scan>_<vp>_<ix>.jpg|png (36 per viewpoint)."),
    model: Path = typer.Option(..., "--model", help="Local BLIP captioning model directory (safetensors)."),
    out: Path = typer.Option(..., "--out", help="Output root: <out>/<scan>/<vp>/<scan>_<vp>.json (NavCoT layout)."),
    prompt: Optional[str] = typer.Option(None, "--prompt", help="Text prefix for conditional captioning, e.g. 'a photo of'."),
    max_new_tokens: int = typer.Option(30, "--max-new-tokens", help="Caption length limit."),
    num_beams: int = typer.Option(1, "--num-beams", help="Beam search width (1 = greedy)."),
    batch_size: int = typer.Option(12, "--batch-size", help="Images per forward pass."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Recaption viewpoints whose file exists."),
    device: str = DeviceOpt,
) -> None:
    """Caption panorama views into the NavCoT 36-view caption layout."""
    from dvvln.llm.hub import ModelLoadError
    from dvvln.llm.vision import BlipCaptioner, caption_panoramas

    try:
        captioner = BlipCaptioner(model, device=device, prompt=prompt, max_new_tokens=max_new_tokens,
                                  num_beams=num_beams, batch_size=batch_size)
        summary = caption_panoramas(
            captioner, images, out, overwrite=overwrite,
            progress=lambda done, total, path: typer.echo(f"[{done}/{total}] {path}", err=True),
        )
    except (ModelLoadError, FileNotFoundError, ValueError, OSError) as error:
        _fail(error)
    typer.echo(json.dumps(summary))


def register(app: typer.Typer) -> None:
    model_app = typer.Typer(
        help="Inspect and try the language model: the embedded SmolLM2 or any local model.",
        no_args_is_help=True,
    )
    model_app.command("info")(info)
    model_app.command("generate")(generate)
    model_app.command("score")(score)
    model_app.command("build-cache")(build_cache)
    model_app.command("merge")(merge)
    model_app.command("average")(average)
    app.add_typer(model_app, name="model")
    app.command("caption")(caption)
