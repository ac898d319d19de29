"""Language-model backends behind one protocol (:mod:`dvvln.llm.base`).

Modules are imported on demand so that light users (the scripted backend, the
HTTP client) never pay for torch/transformers imports:

* :mod:`dvvln.llm.hf` -- HFBackend, local transformers models (safetensors / GGUF)
* :mod:`dvvln.llm.scripted` -- ScriptedBackend, deterministic rules
* :mod:`dvvln.llm.openai_compat` -- OpenAICompatBackend, any /v1/completions server
* :mod:`dvvln.llm.server` -- the server behind ``dvvln serve``
* :mod:`dvvln.llm.loading` -- the one model + adapter loader, over :mod:`dvvln.llm.hub`
  (files, dtypes, tokenizers) and :mod:`dvvln.llm.adapters` (the methods
  :mod:`dvvln.llm.normbias` and :mod:`dvvln.llm.lora`)
* :mod:`dvvln.llm.embedded` -- the packaged SmolLM2-135M-Instruct
* :mod:`dvvln.llm.vision` -- BLIP captions (NavCoT layout) and CLIP scores
* :mod:`dvvln.llm.tiny` -- tiny random models for tests
"""

from dvvln.llm.base import LLMBackend, TokenUsage, prompt_seed

__all__ = ["LLMBackend", "TokenUsage", "prompt_seed"]
