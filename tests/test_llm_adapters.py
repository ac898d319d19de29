"""The shared model/adapter loader: safetensors only, normbias and LoRA round trips."""

from __future__ import annotations

import json

import pytest
import torch

from dvvln.llm import lora, normbias
from dvvln.llm.adapters import read_adapter_config
from dvvln.llm.hub import ModelLoadError
from dvvln.llm.loading import load_causal_lm
from dvvln.llm.hf import HFBackend
from dvvln.llm.tiny import build_tiny_llama, randomize_normbias

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

TEXT = ["Walk past the kitchen and stop.", "Action: C."]


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    return build_tiny_llama(tmp_path_factory.mktemp("tiny") / "model", seed=1)


def logits_of(model, tokenizer):
    batch = tokenizer(TEXT, return_tensors="pt", padding=True)
    with torch.no_grad():
        return model(**batch).logits


def test_refuses_pickle_checkpoints(tmp_path, tiny_dir):
    pickled = tmp_path / "pickled"
    pickled.mkdir()
    (pickled / "config.json").write_text((tiny_dir / "config.json").read_text())
    torch.save({"w": torch.zeros(1)}, pickled / "pytorch_model.bin")
    with pytest.raises(ModelLoadError, match="pickle"):
        load_causal_lm(pickled)
    with pytest.raises(ModelLoadError, match="pickle"):
        load_causal_lm(pickled / "pytorch_model.bin")
    with pytest.raises(ModelLoadError, match="no such file"):
        load_causal_lm(tmp_path / "missing")


def test_apply_normbias_keeps_outputs_and_counts(tiny_dir):
    model, tokenizer = load_causal_lm(tiny_dir)
    before = logits_of(model, tokenizer)
    added = normbias.apply(model)
    config = model.config
    assert config.attention_bias and config.mlp_bias
    hidden, layers = config.hidden_size, config.num_hidden_layers
    kv = config.num_key_value_heads * (hidden // config.num_attention_heads)
    per_layer = hidden + 2 * kv + hidden + 2 * config.intermediate_size + hidden
    assert added == layers * per_layer
    assert torch.allclose(logits_of(model, tokenizer), before)
    trainable = normbias.trainable(model)
    norms = (2 * layers + 1) * hidden
    assert trainable == added + norms
    assert all(p.requires_grad == (n in set(normbias.parameter_names(model))) for n, p in model.named_parameters())


def test_normbias_round_trip_identical_logits(tmp_path, tiny_dir):
    model, tokenizer = load_causal_lm(tiny_dir)
    randomize_normbias(model, seed=0)
    expected = logits_of(model, tokenizer)
    out = normbias.save(model, tmp_path / "adapter", base_model=str(tiny_dir), extra={"steps": 3})
    config = read_adapter_config(out)
    assert config["method"] == "normbias" and config["steps"] == 3
    loaded, tok = load_causal_lm(None, adapter=out)  # base model taken from the adapter
    assert torch.equal(logits_of(loaded, tok), expected)
    backend = HFBackend(None, adapter=out, device="cpu", dtype="fp32", autocast=False)
    assert backend.info()["adapter_method"] == "normbias"
    reference = HFBackend.from_model(model, tokenizer)
    assert backend.score(TEXT, [" go", " up"]) == pytest.approx(reference.score(TEXT, [" go", " up"]), abs=1e-5)


def test_normbias_errors_name_file_and_tensor(tmp_path, tiny_dir):
    from safetensors.torch import save_file

    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "adapter_config.json").write_text(json.dumps({"method": "normbias", "base_model": str(tiny_dir)}))
    save_file({"model.layers.0.nonexistent.bias": torch.zeros(3)}, str(bad / "adapter.safetensors"))
    with pytest.raises(ModelLoadError, match=r"adapter\.safetensors.*nonexistent"):
        load_causal_lm(None, adapter=bad)
    save_file({"model.layers.0.self_attn.q_proj.bias": torch.zeros(5)}, str(bad / "adapter.safetensors"))
    with pytest.raises(ModelLoadError, match="shape"):
        load_causal_lm(None, adapter=bad)
    (bad / "adapter_config.json").write_text(json.dumps({"method": "prefix"}))
    with pytest.raises(ModelLoadError, match="'method'"):
        load_causal_lm(tiny_dir, adapter=bad)
    (bad / "adapter_config.json").write_text("{not json")
    with pytest.raises(ModelLoadError, match="invalid JSON"):
        load_causal_lm(tiny_dir, adapter=bad)


def test_lora_round_trip(tmp_path, tiny_dir):
    from peft import LoraConfig, get_peft_model

    model, tokenizer = load_causal_lm(tiny_dir)
    peft_model = get_peft_model(model, LoraConfig(r=4, lora_alpha=8, target_modules=["q_proj", "v_proj"]))
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for name, param in peft_model.named_parameters():
            if "lora_B" in name:
                param.copy_(torch.randn(param.shape, generator=generator) * 0.2)
    peft_model.eval()
    expected = logits_of(peft_model, tokenizer)
    out = lora.save(peft_model, tmp_path / "lora", base_model=str(tiny_dir))
    assert read_adapter_config(out)["method"] == "lora"
    merged, tok = load_causal_lm(None, adapter=out)
    assert torch.allclose(logits_of(merged, tok), expected, atol=1e-5)
    assert not torch.allclose(expected, logits_of(*load_causal_lm(tiny_dir)), atol=1e-3)


def _perturbed_normbias_adapter(tiny_dir, out):
    model, tokenizer = load_causal_lm(tiny_dir)
    randomize_normbias(model, seed=3)
    return model, tokenizer, normbias.save(model, out, base_model=str(tiny_dir))


def test_merged_export_is_a_plain_checkpoint_with_the_same_outputs(tmp_path, tiny_dir):
    """What vLLM and other engines load: one safetensors checkpoint, same logits."""
    from dvvln.llm.loading import export_merged_model, merged_model_key

    model, tokenizer, adapter = _perturbed_normbias_adapter(tiny_dir, tmp_path / "adapter")
    merged = export_merged_model(None, adapter, tmp_path / "merged")
    assert (merged / "model.safetensors").is_file() and not list(merged.glob("*.bin"))
    assert not (merged / "adapter_config.json").exists()
    config = json.loads((merged / "config.json").read_text())
    assert config["attention_bias"] is True and config["mlp_bias"] is True
    plain, tok = load_causal_lm(merged)  # no adapter: the biases are part of the model
    assert torch.equal(logits_of(plain, tok), logits_of(model, tokenizer))
    # the cache key follows the adapter's bytes
    key = merged_model_key(None, adapter)
    assert key == merged_model_key(None, adapter)
    _, _, other = _perturbed_normbias_adapter(tiny_dir, tmp_path / "other")
    (other / "adapter_config.json").write_text((other / "adapter_config.json").read_text() + " ")
    assert merged_model_key(None, other) != key


def test_merged_export_of_lora(tmp_path, tiny_dir):
    from peft import LoraConfig, get_peft_model

    from dvvln.llm.loading import export_merged_model

    model, tokenizer = load_causal_lm(tiny_dir)
    peft_model = get_peft_model(model, LoraConfig(r=4, lora_alpha=8, target_modules=["q_proj", "v_proj"]))
    with torch.no_grad():
        for name, param in peft_model.named_parameters():
            if "lora_B" in name:
                param.fill_(0.05)
    peft_model.eval()
    expected = logits_of(peft_model, tokenizer)
    adapter = lora.save(peft_model, tmp_path / "lora", base_model=str(tiny_dir))
    merged = export_merged_model(None, adapter, tmp_path / "merged")
    plain, tok = load_causal_lm(merged)
    assert torch.allclose(logits_of(plain, tok), expected, atol=1e-5)
    assert not any("lora" in name for name, _ in plain.named_parameters())


def test_average_adapters_is_the_weighted_mean_and_keeps_what_agrees(tmp_path, tiny_dir):
    from safetensors.torch import load_file

    from dvvln.llm.averaging import average_adapters

    sources = []
    for seed in (3, 4):
        model, _ = load_causal_lm(tiny_dir)
        randomize_normbias(model, seed=seed)
        sources.append(normbias.save(model, tmp_path / f"s{seed}", base_model=str(tiny_dir),
                                     extra={"option_order": "straight-first", "seed": seed, "step": 10 * seed}))
    out = average_adapters(sources, tmp_path / "soup", weights=[1, 3])
    a, b, mean = (load_file(str(p / "adapter.safetensors")) for p in (*sources, out))
    assert set(mean) == set(a)
    for name in a:
        assert torch.allclose(mean[name], 0.25 * a[name] + 0.75 * b[name], atol=1e-7)
    config = read_adapter_config(out)
    assert config["method"] == "normbias" and config["option_order"] == "straight-first"
    assert "seed" not in config and "step" not in config  # one run's fields: kept per source
    assert [(s["adapter"], s["weight"], s["seed"]) for s in config["averaged_from"]] == [
        (str(sources[0]), 0.25, 3), (str(sources[1]), 0.75, 4)]
    # it loads like any adapter, and its outputs are neither source's
    soup, tokenizer = load_causal_lm(None, adapter=out)
    logits = logits_of(soup, tokenizer)
    for source in sources:
        assert not torch.allclose(logits, logits_of(*load_causal_lm(None, adapter=source)), atol=1e-4)
    # equal weights by default; averaging an adapter with itself gives it back
    same = average_adapters([sources[0], sources[0]], tmp_path / "same")
    assert "seed" not in read_adapter_config(same)  # even where the sources agree
    assert torch.equal(load_file(str(same / "adapter.safetensors"))["model.norm.weight"], a["model.norm.weight"])


def test_average_adapters_refuses_what_cannot_be_averaged(tmp_path, tiny_dir):
    from peft import LoraConfig, get_peft_model

    from dvvln.llm.averaging import average_adapters

    model, _ = load_causal_lm(tiny_dir)
    randomize_normbias(model, seed=5)
    left = normbias.save(model, tmp_path / "left", base_model=str(tiny_dir), extra={"option_order": "left-to-right"})
    shuffled = normbias.save(model, tmp_path / "shuf", base_model=str(tiny_dir), extra={"option_order": "shuffled"})
    with pytest.raises(ModelLoadError, match=r"shuf.*'option_order'"):
        average_adapters([left, shuffled], tmp_path / "out")
    with pytest.raises(ValueError, match="2 weights for 3"):
        average_adapters([left, left, left], tmp_path / "out", weights=[1, 2])
    with pytest.raises(ValueError, match="positive"):
        average_adapters([left, left], tmp_path / "out", weights=[1, -1])
    with pytest.raises(ValueError, match="at least two"):
        average_adapters([left], tmp_path / "out")
    with pytest.raises(ValueError, match="one of the adapters averaged"):
        average_adapters([left, shuffled], left)  # never over a source
    # another layout: one tensor fewer
    from safetensors.torch import load_file, save_file

    fewer = tmp_path / "fewer"
    fewer.mkdir()
    (fewer / "adapter_config.json").write_text((left / "adapter_config.json").read_text())
    tensors = load_file(str(left / "adapter.safetensors"))
    tensors.pop("model.norm.weight")
    save_file(tensors, str(fewer / "adapter.safetensors"))
    with pytest.raises(ModelLoadError, match=r"fewer.*model\.norm\.weight.*missing"):
        average_adapters([left, fewer], tmp_path / "out")
    lora_model = get_peft_model(load_causal_lm(tiny_dir)[0], LoraConfig(r=2, target_modules=["q_proj"]))
    lora_dir = lora.save(lora_model, tmp_path / "lora", base_model=str(tiny_dir))
    with pytest.raises(ModelLoadError, match="LoRA"):
        average_adapters([lora_dir, lora_dir], tmp_path / "out")
    assert not (tmp_path / "out").exists()
