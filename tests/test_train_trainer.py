"""Bias tuning / LoRA training on a tiny random Llama: what trains, save/load, resume."""

from __future__ import annotations

import json
import random
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from dvvln.agent import prompts
from dvvln.llm import normbias
from dvvln.llm.loading import load_causal_lm
from dvvln.train.config import TrainConfig
from dvvln.train.data import collate, read_records, tokenize_records
from dvvln.train.labels import write_jsonl
from dvvln.train.loss import target_loss_sum
from dvvln.train.optim import lr_lambda, make_optimizer
from dvvln.train.trainer import prepare_model, train

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def tiny_model(tiny_llama) -> Path:
    return tiny_llama  # tests/conftest.py


@pytest.fixture(scope="module")
def train_file(tmp_path_factory) -> Path:
    """Navigation records of all four tasks with varied lengths (a few dozen)."""
    rng = random.Random(0)
    rooms = ["kitchen", "sofa", "door", "stairs", "bedroom", "window", "table"]
    records = []
    for i in range(24):
        picked = rng.sample(rooms, rng.randint(2, 5))
        options = prompts.letter_options(["stop"] + [f"go forward to a {room}" for room in picked])
        letter = prompts.option_letter(rng.randint(0, len(picked)))
        history = [f"turn left to a {room}" for room in rng.sample(rooms, rng.randint(0, 2))]
        instruction = f"Walk to the {picked[0]} and stop."
        for task in ("pred", "vm", "act", "cot"):
            records.append({
                "task": task, "episode_id": str(i), "step": 0,
                "prompt": prompts.build_task_prompt(task, instruction, options, history),
                "target": prompts.task_target(task, picked[0], letter),
            })
    path = tmp_path_factory.mktemp("data") / "train.jsonl"
    write_jsonl(records, path)
    return path


def _config(tiny_model, train_file, out, **overrides) -> TrainConfig:
    settings = dict(
        train=str(train_file), out=str(out), model=str(tiny_model), stage="finetune", steps=6,
        lr=1e-2, warmup=2, batch_tokens=1024, save_every=100, eval_every=100,
    )
    settings.update(overrides)
    return TrainConfig(**settings)


def _logits(model, tokenizer, text: str) -> torch.Tensor:
    ids = tokenizer(text, return_tensors="pt")
    model.eval()
    with torch.no_grad():
        return model(**ids).logits


def test_only_normbias_parameters_change(tiny_model, train_file, tmp_path):
    config = _config(tiny_model, train_file, tmp_path / "run", autocast="none")
    initial, _, count = prepare_model(config)
    before = {k: v.clone() for k, v in initial.state_dict().items()}
    declared = set(normbias.parameter_names(initial))
    assert count == sum(initial.get_parameter(n).numel() for n in declared)
    assert all(n.endswith("bias") or "norm" in n for n in declared)
    assert all(float(initial.get_parameter(n).detach().abs().max()) == 0.0 for n in declared if n.endswith("bias"))
    result = train(config, progress=False, log=lambda _: None)
    after = result.model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed == declared
    assert result.trainable_parameters == count
    saved = load_file(str(result.adapter / "adapter.safetensors"))
    assert set(saved) == declared
    meta = json.loads((result.adapter / "adapter_config.json").read_text())
    assert meta["method"] == "normbias" and meta["trainable_parameters"] == count
    assert meta["base_model"] == str(Path(tiny_model).resolve()) and meta["seed"] == 0
    assert meta["in_context_example"] is False  # evaluation builds its prompts the same way
    assert "tfv_prompt" not in meta  # no TFV records, nothing to record
    assert meta["option_order"] == "left-to-right"  # records from before the field: the old lettering
    assert "captions" not in meta and "caption_words" not in meta  # likewise: nothing to check against


def test_evaluation_prompts_follow_the_adapter():
    """An adapter trained without the in-context example is evaluated without it; a
    bare model gets the example; an explicit setting wins."""
    from types import SimpleNamespace

    from dvvln.eval.setup import EvalSettings, prompt_example_for

    bare = SimpleNamespace(adapter_config=None)
    trained = SimpleNamespace(adapter_config={"method": "normbias", "in_context_example": False})
    with_example = SimpleNamespace(adapter_config={"method": "normbias", "in_context_example": True})
    older = SimpleNamespace(adapter_config={"method": "normbias"})
    server = SimpleNamespace()
    default = EvalSettings()
    assert prompt_example_for(bare, default) is True
    assert prompt_example_for(server, default) is True
    assert prompt_example_for(trained, default) is False
    assert prompt_example_for(older, default) is False
    assert prompt_example_for(with_example, default) is True
    assert prompt_example_for(trained, EvalSettings(in_context_example=True)) is True


def test_an_adapter_trained_on_the_earlier_tfv_prompt_is_flagged(tiny_model, train_file, tmp_path):
    import warnings
    from types import SimpleNamespace

    from dvvln.eval.setup import EvalSettings, make_navigator

    records = [json.loads(line) for line in Path(train_file).read_text().splitlines()]
    cot = next(r for r in records if r["task"] == "cot")
    tfv = dict(cot, task="tfv", target=" True",
               prompt=cot["prompt"] + " Prediction: x. View match: B supports the prediction. Action: B.\n"
               + prompts.TFV_QUESTION)
    with_tfv = tmp_path / "with_tfv.jsonl"
    with_tfv.write_text("\n".join(json.dumps(r) for r in records + [tfv]) + "\n")
    result = train(_config(tiny_model, with_tfv, tmp_path / "run", steps=1, tasks=("cot", "tfv")), progress=False,
                   log=lambda _: None)
    meta = json.loads((result.adapter / "adapter_config.json").read_text())
    assert meta["tfv_prompt"] == prompts.TFV_PROMPT_STYLE
    earlier = SimpleNamespace(adapter="old", adapter_config={"tfv_prompt": "task-line"})
    for selector in ("dual", "tfv", "dual-ev", "dual-adaptive"):
        with pytest.warns(UserWarning, match="task-line"):
            make_navigator(earlier, EvalSettings(selector=selector))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_navigator(earlier, EvalSettings(selector="greedy"))  # no TFV in greedy: nothing to say
        make_navigator(earlier, EvalSettings(selector="mev"))
        make_navigator(SimpleNamespace(adapter="new", adapter_config=meta), EvalSettings(selector="dual"))


def test_the_adapter_records_its_option_order_and_evaluation_follows_it(tiny_model, train_file, tmp_path):
    from types import SimpleNamespace

    from dvvln.env.errors import DataFormatError
    from dvvln.env.observations import Observation, Option
    from dvvln.eval.backends import adapter_option_order
    from dvvln.eval.setup import EvalSettings, make_navigator, option_order_for

    records = [dict(json.loads(line), option_order="straight-first") for line in Path(train_file).read_text().splitlines()]
    straight = tmp_path / "straight.jsonl"
    write_jsonl(records, straight)
    result = train(_config(tiny_model, straight, tmp_path / "run", steps=1), progress=False, log=lambda _: None)
    meta = json.loads((result.adapter / "adapter_config.json").read_text())
    assert meta["option_order"] == "straight-first"
    assert adapter_option_order(str(result.adapter)) == "straight-first"
    assert adapter_option_order("none") is None
    backend = SimpleNamespace(adapter=str(result.adapter), adapter_config=meta)
    assert option_order_for(backend, EvalSettings()) == "straight-first"
    assert option_order_for(SimpleNamespace(adapter_config=None), EvalSettings()) is None  # a bare model takes any
    assert option_order_for(backend, EvalSettings(option_order="left-to-right")) == "left-to-right"  # explicit wins
    navigator = make_navigator(backend, EvalSettings(selector="greedy"))
    lettered_the_old_way = Observation("scan", "vp", 0.0, [Option("A", None, "stop", "")], order="left-to-right")
    with pytest.raises(ValueError, match="episode e1 step 0: options are lettered left-to-right, but the model was "
                                         "trained on straight-first"):
        navigator.decide([navigator.context("e1", 0, "Walk ahead.", lettered_the_old_way, [])])
    with pytest.raises(ValueError, match="unknown option order"):
        EvalSettings(option_order="random")

    mixed = tmp_path / "mixed.jsonl"
    write_jsonl(records[:7] + [dict(records[7], option_order="left-to-right")], mixed)  # two cot records
    with pytest.raises(DataFormatError, match=r"mixed.jsonl, record line 8 \(1 step 0\), field 'option_order': "
                                              r"option order 'left-to-right', but line 4 has 'straight-first'"):
        train(_config(tiny_model, mixed, tmp_path / "mixed-run", steps=1), progress=False, log=lambda _: None)


def test_reloaded_adapter_reproduces_trained_logits(tiny_model, train_file, tmp_path):
    result = train(_config(tiny_model, train_file, tmp_path / "run"), progress=False, log=lambda _: None)
    text = "Input: Instruction: Walk to the kitchen.\nOutput:"
    trained = _logits(result.model, result.tokenizer, text)
    model, tokenizer = load_causal_lm(None, adapter=result.adapter)
    assert torch.equal(trained, _logits(model, tokenizer, text))
    base, _ = load_causal_lm(str(tiny_model))
    assert not torch.allclose(trained, _logits(base, tokenizer, text))


def test_loss_is_on_target_tokens_only_and_matches_the_hf_loss(tiny_model, train_file):
    model, tokenizer = load_causal_lm(str(tiny_model))
    records = read_records(train_file, limit=5)
    examples, _ = tokenize_records(records, tokenizer)
    batch = collate(examples, tokenizer.pad_token_id)
    loss_sum, count = target_loss_sum(model, batch)
    assert count == sum(e.target_len for e in examples)
    with torch.no_grad():
        reference = model(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"], labels=batch["labels"]).loss
    assert torch.allclose(loss_sum / count, reference, atol=1e-5)
    # changing a prompt token's label-free position does not move the loss; changing a target does
    altered = {k: v.clone() for k, v in batch.items()}
    altered["labels"][0, examples[0].prompt_len] = (int(altered["labels"][0, examples[0].prompt_len]) + 1) % len(tokenizer)
    assert not torch.allclose(target_loss_sum(model, altered)[0], loss_sum)


def test_resume_gives_the_same_final_weights(tiny_model, train_file, tmp_path):
    settings = dict(steps=9, grad_accum=2, batch_tokens=700, save_every=2)
    full = train(_config(tiny_model, train_file, tmp_path / "full", command="dvvln train --out full", **settings),
                 progress=False, log=lambda _: None)
    interrupted = _config(tiny_model, train_file, tmp_path / "part", command="dvvln train --out part", **settings)
    first = train(interrupted, progress=False, log=lambda _: None, stop_after=5)
    assert first.steps == 5 and not (tmp_path / "part" / "adapter").exists()
    with pytest.raises(FileExistsError, match="--resume"):
        train(interrupted, progress=False, log=lambda _: None)
    changed = _config(tiny_model, train_file, tmp_path / "part", resume=True, **{**settings, "steps": 10})
    with pytest.raises(ValueError, match="steps"):
        train(changed, progress=False, log=lambda _: None)
    messages = []
    resumed = train(_config(tiny_model, train_file, tmp_path / "part", resume=True,
                            command="dvvln train --out part --resume", **settings),
                    progress=False, log=messages.append)
    assert "resumed from step 4" in messages  # last checkpoint every 2 steps before the stop at 5
    assert resumed.steps == 9
    # the adapter names the command that started the run, and every segment's
    full_meta = json.loads((full.adapter / "adapter_config.json").read_text())
    resumed_meta = json.loads((resumed.adapter / "adapter_config.json").read_text())
    assert full_meta["commands"] == [full_meta["command"]] == ["dvvln train --out full"]
    assert resumed_meta["commands"] == ["dvvln train --out part", "dvvln train --out part --resume"]
    assert resumed_meta["command"] == "dvvln train --out part"
    a = load_file(str(full.adapter / "adapter.safetensors"))
    b = load_file(str(resumed.adapter / "adapter.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert [r["loss"] for r in full.history] == [r["loss"] for r in resumed.history]


def test_keep_every_keeps_the_checkpoints_of_a_learning_curve(tiny_model, train_file, tmp_path):
    """--keep-every N keeps each checkpoint at a multiple of N beside the newest two, and
    each kept adapter loads; without it only the newest two stay. The curve's points
    count the tokens of earlier runs too."""
    from dvvln.train.checkpoint import checkpoint_dirs, checkpoint_step, curve_points

    for keep_every, expected in ((0, [8, 9]), (4, [4, 8, 9])):
        out = tmp_path / f"keep{keep_every}"
        train(_config(tiny_model, train_file, out, steps=9, batch_tokens=700, save_every=2, keep_every=keep_every),
              progress=False, log=lambda _: None)
        kept = checkpoint_dirs(out)
        assert [checkpoint_step(path) for path in kept] == expected
    model, _ = load_causal_lm(str(tiny_model), adapter=str(kept[0] / "adapter"))
    assert json.loads((kept[0] / "adapter" / "adapter_config.json").read_text())["step"] == 4
    with pytest.raises(ValueError, match="keep_every"):
        _config(tiny_model, train_file, tmp_path / "bad", keep_every=-1)
    tokens = {name: [json.loads(line)["tokens"] for line in (tmp_path / name / "train_log.jsonl").open()]
              for name in ("keep0", "keep4")}
    points = curve_points([tmp_path / "keep4", tmp_path / "keep0"])
    assert [p["point"] for p in points] == ["keep4@4", "keep4@8", "keep4@final", "keep0@8", "keep0@final"]
    assert [p["step"] for p in points] == [4, 8, 9, 8, 9]
    first = sum(tokens["keep4"])
    assert [p["tokens"] for p in points] == [sum(tokens["keep4"][:4]), sum(tokens["keep4"][:8]), first,
                                             first + sum(tokens["keep0"][:8]), first + sum(tokens["keep0"])]
    assert points[2]["adapter"] == str(tmp_path / "keep4" / "adapter")
    (tmp_path / "starting").mkdir()  # a later stage with no logged step yet: the curve so far
    assert curve_points([tmp_path / "keep4", tmp_path / "starting"]) == points[:3]
    # a run still training: its newest checkpoint (step 9) will be replaced, so only 4 and 8 count
    shutil.copytree(tmp_path / "keep4", tmp_path / "running")
    shutil.rmtree(tmp_path / "running" / "adapter")
    assert [p["point"] for p in curve_points([tmp_path / "running"])] == ["running@4", "running@8"]


def test_a_memory_limit_stops_at_a_checkpoint_and_resume_finishes_the_same_run(tiny_model, train_file, tmp_path):
    """Over the limit, training stops right after a checkpoint (so nothing is lost);
    resuming without the limit ends with the uninterrupted run's weights."""
    from dvvln.train.checkpoint import resident_gb

    assert resident_gb() > 0.01
    settings = dict(steps=6, batch_tokens=700, save_every=2)
    full = train(_config(tiny_model, train_file, tmp_path / "full", **settings), progress=False, log=lambda _: None)
    messages = []
    limited = train(_config(tiny_model, train_file, tmp_path / "part", max_resident_gb=0.001, **settings),
                    progress=False, log=messages.append)
    assert limited.stopped_for_memory and limited.steps == 2
    assert any("stopped at the step-2 checkpoint" in m for m in messages)
    assert not (tmp_path / "part" / "adapter").exists()
    resumed = train(_config(tiny_model, train_file, tmp_path / "part", resume=True, **settings),
                    progress=False, log=lambda _: None)
    assert not resumed.stopped_for_memory and resumed.steps == 6
    a = load_file(str(full.adapter / "adapter.safetensors"))
    b = load_file(str(resumed.adapter / "adapter.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # a generous limit never stops a run, and a limit that is not positive is refused
    roomy = train(_config(tiny_model, train_file, tmp_path / "roomy", max_resident_gb=1e6, **settings),
                  progress=False, log=lambda _: None)
    assert not roomy.stopped_for_memory and roomy.steps == 6
    with pytest.raises(ValueError, match="max_resident_gb"):
        _config(tiny_model, train_file, tmp_path / "bad", max_resident_gb=0, **settings)


def test_lora_trains_adapters_only_and_reloads(tiny_model, train_file, tmp_path):
    result = train(_config(tiny_model, train_file, tmp_path / "lora", method="lora", lora_r=4, steps=4),
                   progress=False, log=lambda _: None)
    trainable = [n for n, p in result.model.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n for n in trainable)
    assert (result.adapter / "adapter_model.safetensors").is_file()
    meta = json.loads((result.adapter / "dvvln_adapter.json").read_text())
    assert meta["method"] == "lora" and meta["trainable_parameters"] == result.trainable_parameters
    text = "Input: Instruction: Walk to the sofa.\nOutput:"
    trained = _logits(result.model, result.tokenizer, text)
    unmerged, tokenizer = load_causal_lm(None, adapter=result.adapter, merge_lora=False)
    assert torch.equal(trained, _logits(unmerged, tokenizer, text))
    merged, _ = load_causal_lm(None, adapter=result.adapter)
    assert torch.allclose(trained, _logits(merged, tokenizer, text), atol=1e-5)


def test_pretrain_then_finetune_from_the_pretrained_adapter(tiny_model, train_file, tmp_path):
    pre = train(_config(tiny_model, train_file, tmp_path / "pre", stage="pretrain", steps=3),
                progress=False, log=lambda _: None)
    assert pre.train_examples == 72
    finetune = _config(tiny_model, train_file, tmp_path / "ft", stage="finetune", init=str(pre.adapter), steps=2)
    model, _, _ = prepare_model(finetune)
    saved = load_file(str(pre.adapter / "adapter.safetensors"))
    assert all(torch.equal(model.get_parameter(k), v) for k, v in saved.items())
    result = train(finetune, progress=False, log=lambda _: None)
    assert result.train_examples == 24
    assert json.loads((result.adapter / "adapter_config.json").read_text())["init"] == str(pre.adapter)
    with pytest.raises(ValueError, match="is normbias"):
        prepare_model(_config(tiny_model, train_file, tmp_path / "x", method="lora", init=str(pre.adapter)))


def test_warmup_then_cosine_schedule_and_decay_groups(tiny_model, train_file, tmp_path):
    factor = lr_lambda(total_steps=10, warmup=2, min_ratio=0.0)
    values = [factor(s) for s in range(10)]
    assert values[0] == 0.5 and values[1] == 1.0 and values[2] == 1.0
    assert all(a >= b for a, b in zip(values[2:], values[3:])) and values[-1] < 0.05
    config = _config(tiny_model, train_file, tmp_path / "run")
    model, _, _ = prepare_model(config)
    groups = make_optimizer(model, config).param_groups
    assert [g["weight_decay"] for g in groups] == [0.0]
    config.decay_1d = True
    assert [g["weight_decay"] for g in make_optimizer(model, config).param_groups] == [0.02]


def test_validation_loss_is_logged(tiny_model, train_file, tmp_path):
    result = train(_config(tiny_model, train_file, tmp_path / "run", val=str(train_file), eval_every=3),
                   progress=False, log=lambda _: None)
    logged = [json.loads(line) for line in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logged if "val_loss" in r] == [3, 6]
    assert result.val_loss == logged[-1]["val_loss"] or abs(result.val_loss - logged[-1]["val_loss"]) < 1e-6
    assert logged[-1]["loss"] < logged[0]["loss"]


@pytest.mark.slow
def test_embedded_model_bias_tuning_layout_and_one_step(tmp_path):
    """SmolLM2-135M: the paper's layout gives 30 x (5,184 biases + 1,152 norm weights) + 576."""
    config = TrainConfig(train="unused.jsonl", out=str(tmp_path), model="embedded", steps=1)
    model, tokenizer, count = prepare_model(config)
    assert count == 30 * (5184 + 1152) + 576 == 190_656
    record = {"task": "act", "prompt": prompts.build_task_prompt("act", "Walk to the sofa.", ["A. stop", "B. go forward to a sofa"], []),
              "target": prompts.action_target("B")}
    examples, _ = tokenize_records([record], tokenizer)
    batch = collate(examples, tokenizer.pad_token_id)
    loss, n = target_loss_sum(model, batch, "bf16")
    (loss / n).backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None for g in grads) and any(float(g.abs().sum()) > 0 for g in grads)
    assert all(p.grad is None for p in model.parameters() if not p.requires_grad)


def test_full_fine_tuning_trains_every_parameter_reloads_resumes_and_merges(tiny_model, train_file, tmp_path):
    from dvvln.llm import full
    from dvvln.llm.hub import ModelLoadError
    from dvvln.llm.loading import export_merged_model
    from dvvln.train.trainer import train as run

    base, tokenizer = load_causal_lm(tiny_model)
    settings = dict(method="full", steps=5, lr=1e-3, save_every=2, autocast="none")
    result = run(_config(tiny_model, train_file, tmp_path / "full", **settings), progress=False, log=lambda _: None)
    assert result.trainable_parameters == sum(p.numel() for p in base.parameters())
    changed = [n for n, p in result.model.named_parameters() if not torch.equal(p, base.get_parameter(n))]
    assert len(changed) == len(list(result.model.named_parameters()))  # every tensor moved, matrices included
    meta = json.loads((result.adapter / "adapter_config.json").read_text())
    assert meta["method"] == "full" and meta["trainable_parameters"] == result.trainable_parameters
    text = "Input: Instruction: Walk to the sofa.\nOutput:"
    trained = _logits(result.model, result.tokenizer, text)
    reloaded, tok = load_causal_lm(None, adapter=result.adapter)
    assert torch.equal(trained, _logits(reloaded, tok, text))
    assert not torch.allclose(trained, _logits(base, tokenizer, text), atol=1e-4)
    # interrupted, then resumed: the same weights as the uninterrupted run
    part = _config(tiny_model, train_file, tmp_path / "part", **settings)
    run(part, progress=False, log=lambda _: None, stop_after=3)
    resumed = run(_config(tiny_model, train_file, tmp_path / "part", resume=True, **settings),
                  progress=False, log=lambda _: None)
    a = load_file(str(result.adapter / full.WEIGHTS))
    b = load_file(str(resumed.adapter / full.WEIGHTS))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # merged: a plain checkpoint with the same outputs
    merged, tok = load_causal_lm(export_merged_model(None, result.adapter, tmp_path / "merged"))
    assert torch.equal(trained, _logits(merged, tok, text))
    # a file for another model is refused by name
    from safetensors.torch import save_file

    bad = tmp_path / "bad"
    shutil.copytree(result.adapter, bad)
    save_file({k: v for k, v in a.items() if "layers.0." not in k}, str(bad / full.WEIGHTS))
    with pytest.raises(ModelLoadError, match="model.safetensors.*missing"):
        load_causal_lm(None, adapter=bad)


def test_a_time_budget_plans_the_steps_and_resume_keeps_them(tiny_model, train_file, tmp_path):
    from typer.testing import CliRunner

    from dvvln.cli import app

    out = tmp_path / "budget"
    args = ["train", "--train", str(train_file), "--out", str(out), "--model", str(tiny_model), "--budget-seconds",
            "12", "--batch-tokens", "1024", "--save-every", "2", "--no-progress", "--autocast", "none", "--threads", "1"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "measured" in result.output and "tokens/s" in result.output
    planned = json.loads((out / "train_config.json").read_text())["steps"]
    line = next(l for l in result.output.splitlines() if l.startswith("measured"))
    assert f"--steps {planned} reproduces" in line and planned >= 2
    assert len([json.loads(l) for l in (out / "train_log.jsonl").read_text().splitlines()]) == planned
    # resuming a finished budgeted run keeps its planned count (no new plan, nothing changes)
    again = CliRunner().invoke(app, [*args, "--resume"])
    assert again.exit_code == 0, again.output
    assert f"budget: resuming the planned {planned:,} steps" in again.output
    assert json.loads((out / "train_config.json").read_text())["steps"] == planned


def test_autocast_auto_picks_bf16_only_where_it_is_fast(monkeypatch, tmp_path):
    """The default, auto, resolves when the config is made: bf16 on a GPU and on a CPU
    with native bf16, fp32 elsewhere (emulated bf16 on AVX2 is several times slower);
    the resolved value is what the run folder and the resume key record."""
    from dvvln.llm import numerics

    base = dict(train=str(tmp_path / "t.jsonl"), out=str(tmp_path / "run"))
    for fast, expected in ((True, "bf16"), (False, "none")):
        monkeypatch.setattr(numerics, "cpu_has_fast_bf16", lambda fast=fast: fast)
        config = TrainConfig(**base)
        assert config.autocast == expected and config.resume_key()["autocast"] == expected
        assert TrainConfig(**base, device="cuda").autocast == "bf16"
        assert TrainConfig(**base, autocast="none").autocast == "none"
        assert TrainConfig(**base, autocast="bf16").autocast == "bf16"
    with pytest.raises(ValueError, match="expected auto, bf16 or none"):
        TrainConfig(**base, autocast="fp16")


def test_the_adapter_records_its_captions_and_evaluation_warns_on_others(tiny_model, train_file, tmp_path):
    import warnings
    from types import SimpleNamespace

    from dvvln.eval.setup import EvalSettings, make_navigator

    records = [dict(json.loads(line), captions="navgpt-summarized", caption_words=6)
               for line in Path(train_file).read_text().splitlines()]
    six = tmp_path / "six.jsonl"
    write_jsonl(records, six)
    result = train(_config(tiny_model, six, tmp_path / "run", steps=1), progress=False, log=lambda _: None)
    meta = json.loads((result.adapter / "adapter_config.json").read_text())
    assert (meta["captions"], meta["caption_words"]) == ("navgpt-summarized", 6)
    from dvvln.llm.adapters import PROMPT_FIELDS
    from dvvln.train.adapter import adapter_meta

    # every prompt setting the trainer records is one that averaging checks and eval may read
    assert set(adapter_meta(records, str(six))) <= set(PROMPT_FIELDS)
    backend = SimpleNamespace(adapter=str(result.adapter), adapter_config=meta)
    with pytest.warns(UserWarning, match=r"cut to 6 words, but this run shows navgpt-summarized captions cut to "
                                         r"12 words: pass --captions navgpt-summarized --caption-words 6"):
        make_navigator(backend, EvalSettings(selector="greedy"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_navigator(backend, EvalSettings(selector="greedy", caption_words=6))
        make_navigator(SimpleNamespace(adapter="bare", adapter_config=None), EvalSettings(selector="greedy"))
    # a mix of caption forms records none
    mixed = tmp_path / "mixed.jsonl"
    write_jsonl(records[:-1] + [dict(records[-1], caption_words=12)], mixed)
    result = train(_config(tiny_model, mixed, tmp_path / "mixed-run", steps=1), progress=False, log=lambda _: None)
    assert "captions" not in json.loads((result.adapter / "adapter_config.json").read_text())
