"""``POST /v1/chat/completions`` for ``dvvln serve`` (:mod:`dvvln.llm.server`).

The messages are rendered with the served model's chat template (the embedded
SmolLM2-135M-Instruct has one; a model without one is refused), then generated like
a completion: ``n``, ``temperature``, ``top_p``, ``max_tokens`` (or
``max_completion_tokens``), ``stop`` and ``seed`` mean what they mean there, so the
same request gives the same answers as the local backend on the rendered prompt.
``logprobs: true`` (with ``top_logprobs`` up to 20) adds, per answer token, its
log-probability and the most likely alternatives, from one fp32 forward over the
prompt and the answer re-tokenized; an empty answer (the model ended at once) gets
one entry for the end token, so a one-token probe always has alternatives.
"""

from __future__ import annotations

import time
import uuid
from typing import Any

from dvvln.llm.server import RequestError, request_number
from dvvln.llm.util import common_prefix_length, normalize_stop

ROLES = ("system", "user", "assistant")
MAX_TOP_LOGPROBS = 20


def check_messages(messages: Any) -> list[dict]:
    if not isinstance(messages, list) or not messages:
        raise RequestError("field 'messages' must be a non-empty list of {role, content} objects")
    checked = []
    for index, message in enumerate(messages):
        if not isinstance(message, dict) or message.get("role") not in ROLES:
            raise RequestError(f"messages[{index}].role must be one of {', '.join(ROLES)}")
        content = message.get("content")
        if isinstance(content, list):  # content parts: text only
            if not all(isinstance(p, dict) and p.get("type") == "text" and isinstance(p.get("text"), str)
                       for p in content):
                raise RequestError(f"messages[{index}].content: only text parts are supported")
            content = "".join(p["text"] for p in content)
        if not isinstance(content, str):
            raise RequestError(f"messages[{index}].content must be a string")
        checked.append({"role": message["role"], "content": content})
    return checked


def render(tokenizer, messages: list[dict]) -> str:
    """The prompt text of ``messages`` under the tokenizer's chat template."""
    if tokenizer is None or not getattr(tokenizer, "chat_template", None):
        raise RequestError("the served model has no chat template: use /v1/completions")
    return tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)


def chat_completion(service, body: Any) -> dict[str, Any]:
    """The answer to one chat request (``service``: the server's CompletionService)."""
    if not isinstance(body, dict):
        raise RequestError("request body must be a JSON object")
    model = body.get("model")
    if model not in (None, "", "default", service.model_name):
        raise RequestError(f"unknown model {model!r}; this server serves {service.model_name!r}")
    messages = check_messages(body.get("messages"))
    n = request_number(body, "n", 1, int, 1, service.max_n)
    temperature = request_number(body, "temperature", 1.0, float, 0.0, 100.0)
    top_p = request_number(body, "top_p", 1.0, float, 0.0, 1.0)
    if top_p == 0:
        raise RequestError("field 'top_p' must be > 0")
    key = "max_completion_tokens" if body.get("max_completion_tokens") is not None else "max_tokens"
    max_tokens = request_number(body, key, 256, int, 0, service.max_tokens_limit)
    seed = request_number(body, "seed", 0, int)
    stop = body.get("stop")
    if stop is not None and not isinstance(stop, str) and not (
            isinstance(stop, list) and all(isinstance(s, str) for s in stop)):
        raise RequestError("field 'stop' must be a string or a list of strings")
    logprobs = body.get("logprobs", False)
    if not isinstance(logprobs, bool) and logprobs is not None:
        raise RequestError("field 'logprobs' must be true or false")
    top = request_number(body, "top_logprobs", 0, int, 0, MAX_TOP_LOGPROBS)
    if top and not logprobs:
        raise RequestError("field 'top_logprobs' needs 'logprobs': true")
    backend = service.backend
    prompt = render(getattr(backend, "tokenizer", None), messages)
    with service.lock:
        texts = backend.generate([prompt], n=n, temperature=temperature, top_p=top_p, max_new_tokens=max_tokens,
                                 stop=normalize_stop(stop), seed=seed)[0]
        usage = getattr(backend, "last_usage", None)
        reasons = (getattr(backend, "last_finish_reasons", None) or [[]])[0]
        prompt_tokens = usage.prompt_tokens if usage is not None else 0
        completion_tokens = usage.generated_tokens if usage is not None else 0
        details = [answer_logprobs(backend, prompt, text, top) if logprobs else None for text in texts]
    choices = [{"index": j, "message": {"role": "assistant", "content": text}, "logprobs": details[j],
                "finish_reason": reasons[j] if j < len(reasons) else "stop"} for j, text in enumerate(texts)]
    return {
        "id": f"chatcmpl-{uuid.uuid4().hex[:24]}", "object": "chat.completion", "created": int(time.time()),
        "model": service.model_name, "choices": choices,
        "usage": {"prompt_tokens": prompt_tokens, "completion_tokens": completion_tokens,
                  "total_tokens": prompt_tokens + completion_tokens},
    }


def answer_logprobs(backend, prompt: str, text: str, top: int) -> dict:
    """``{"content": [{token, logprob, bytes, top_logprobs}, ...]}`` for ``text`` after ``prompt``."""
    import torch

    tokenizer = backend.tokenizer
    context = backend.encode(prompt)
    full = backend.encode(prompt + text)
    split = common_prefix_length(context, full)
    answer = full[split:]
    if not answer:
        end = tokenizer.eos_token_id
        answer, full = [end], context + [end]
        split = len(context)
    if split == 0:
        raise RequestError("cannot score an answer after an empty prompt")
    device = next(backend.model.parameters()).device
    with torch.no_grad():
        logits = backend.model(input_ids=torch.tensor([full], device=device)).logits[0].float()
    rows = torch.log_softmax(logits[split - 1: len(full) - 1], dim=-1).cpu()
    content = []
    for position, token in enumerate(answer):
        row = rows[position]
        values, ids = torch.topk(row, top) if top else (row[:0], row[:0].long())
        content.append({**_entry(tokenizer, token, float(row[token])),
                        "top_logprobs": [_entry(tokenizer, int(i), float(v)) for v, i in zip(values, ids)]})
    return {"content": content}


def _entry(tokenizer, token: int, logprob: float) -> dict:
    text = tokenizer.decode([token])
    return {"token": text, "logprob": logprob, "bytes": list(text.encode("utf-8"))}
