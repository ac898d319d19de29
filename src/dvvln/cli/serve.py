"""`dvvln serve`: an OpenAI-compatible completions and chat server over a local model."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer

from dvvln.cli.common import fail


def serve(
    model: Optional[str] = typer.Option(
        None, "--model", help="Model directory, .gguf file or 'embedded' (default: adapter base, else embedded)."
    ),
    adapter: Optional[Path] = typer.Option(None, "--adapter", help="Adapter directory (normbias or LoRA)."),
    host: str = typer.Option("127.0.0.1", "--host", help="Bind address (loopback by default; 0.0.0.0 exposes it)."),
    port: int = typer.Option(8000, "--port", help="TCP port (0 picks a free one)."),
    served_name: Optional[str] = typer.Option(None, "--served-model-name", help="Model id reported by /v1/models."),
    dtype: str = typer.Option("auto", "--dtype", help="auto, fp32 or bf16 weights."),
    device: str = typer.Option("auto", "--device", help="auto, cpu or cuda."),
    threads: Optional[int] = typer.Option(None, "--threads", help="CPU threads for torch."),
    autocast: str = typer.Option(
        "auto", "--autocast", help="bf16 autocast over fp32 weights: auto (on CPUs with native bf16), on or off."
    ),
    batch_size: int = typer.Option(64, "--batch-size", help="Most sequences decoded at once."),
    # test-only knobs, left out of --help
    fail_rate: float = typer.Option(0.0, "--fail-rate", hidden=True,
                                    help="Answer this share of requests with 503 (testing retries)."),
    fail_seed: int = typer.Option(0, "--fail-seed", hidden=True, help="Seed of the injected failures."),
    api_key_env: Optional[str] = typer.Option(
        None, "--api-key-env", help="Require 'Authorization: Bearer <key>' with the key read from this env variable."
    ),
    verbose: bool = typer.Option(False, "--verbose", help="Log every request."),
) -> None:
    """Serve /v1/completions, /v1/chat/completions and /v1/models (OpenAI-compatible) over a local model."""
    from dvvln.cli.model import parse_autocast
    from dvvln.llm.hub import ModelLoadError
    from dvvln.llm.hf import HFBackend
    from dvvln.llm.server import make_server

    if not 0 <= fail_rate < 1:
        fail(f"--fail-rate must be in [0, 1), got {fail_rate}")
    for name, value in (("--batch-size", batch_size), ("--threads", threads)):
        if value is not None and value < 1:
            fail(f"{name} must be >= 1, got {value}")
    if not 0 <= port <= 65535:
        fail(f"--port must be in 0..65535, got {port}")
    autocast_mode = parse_autocast(autocast)
    api_key = None
    if api_key_env:
        api_key = os.environ.get(api_key_env)
        if not api_key:
            fail(f"environment variable {api_key_env} is empty or unset")
    try:
        backend = HFBackend(model if (model or adapter) else "embedded", adapter=adapter, device=device,
                            dtype=dtype, threads=threads, batch_size=batch_size,
                            autocast=autocast_mode)
        server = make_server(backend, served_name or backend.name, host=host, port=port,
                             fail_rate=fail_rate, fail_seed=fail_seed, api_key=api_key, verbose=verbose)
    except (ModelLoadError, FileNotFoundError, ValueError, OSError) as error:
        fail(error)
    typer.echo(f"serving {server.service.model_name} at {server.url}", err=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


def register(app: typer.Typer) -> None:
    app.command("serve")(serve)
