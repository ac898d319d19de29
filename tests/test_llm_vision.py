"""BLIP captioning into the NavCoT layout and CLIP image-text scores, on tiny
random models and generated images."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dvvln.llm.vision import (
    BlipCaptioner,
    ClipScorer,
    build_tiny_blip,
    build_tiny_clip,
    caption_panoramas,
    find_panoramas,
)

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def write_views(folder, scan, viewpoint, seed, views=range(36)):
    from PIL import Image

    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    for ix in views:
        pixels = rng.integers(0, 255, (24, 40, 3), dtype=np.uint8)
        Image.fromarray(pixels).save(folder / f"{scan}_{viewpoint}_{ix}.{'png' if ix % 2 else 'jpg'}")


@pytest.fixture(scope="module")
def blip_dir(tmp_path_factory):
    return build_tiny_blip(tmp_path_factory.mktemp("blip") / "model")


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory):
    return build_tiny_clip(tmp_path_factory.mktemp("clip") / "model")


def test_caption_panoramas_navcot_layout_and_resume(tmp_path, blip_dir):
    images = tmp_path / "images"
    write_views(images / "scanA", "scanA", "vp1", seed=0)  # nested folders are searched too
    write_views(images, "scanB", "vp2", seed=1)
    captioner = BlipCaptioner(blip_dir, device="cpu", max_new_tokens=6)
    out = tmp_path / "captions"
    assert caption_panoramas(captioner, images, out) == {"viewpoints": 2, "written": 2, "skipped": 0}
    path = out / "scanA" / "vp1" / "scanA_vp1.json"
    data = json.loads(path.read_text())
    assert list(data) == [f"scanA_vp1_{ix}" for ix in range(36)]
    assert all(isinstance(text, str) and text for text in data.values())
    # direct captions agree (deterministic decoding)
    direct = captioner.caption([images / "scanA" / "scanA_vp1_0.jpg", images / "scanA" / "scanA_vp1_1.png"])
    assert direct == [data["scanA_vp1_0"], data["scanA_vp1_1"]]
    # resume: existing files are kept
    path.write_text(json.dumps({"scanA_vp1_0": "kept"}))
    assert caption_panoramas(captioner, images, out)["skipped"] == 2
    assert json.loads(path.read_text()) == {"scanA_vp1_0": "kept"}
    assert caption_panoramas(captioner, images, out, overwrite=True)["written"] == 2
    assert json.loads(path.read_text()) == data


def test_incomplete_panorama_is_an_error(tmp_path):
    write_views(tmp_path, "scanA", "vp1", seed=0, views=[ix for ix in range(36) if ix != 7])
    with pytest.raises(ValueError, match=r"scanA/vp1 lacks views \[7\]"):
        find_panoramas(tmp_path)
    write_views(tmp_path, "scanA", "vp1", seed=0, views=[40])
    with pytest.raises(ValueError, match="out of range"):
        find_panoramas(tmp_path)


def test_clip_scores_match_model_forward(tmp_path, clip_dir):
    from PIL import Image

    write_views(tmp_path, "s", "v", seed=3, views=range(3))
    files = sorted(tmp_path.glob("*"))
    scorer = ClipScorer(clip_dir, device="cpu")
    texts = ["a kitchen", "the stairs with a red rug", "a white door"]
    matrix = scorer.score(files, texts)
    assert matrix.shape == (3, 3)
    images = [Image.open(f).convert("RGB") for f in files]
    tokens = scorer.tokenizer(texts, padding=True, return_tensors="pt")
    pixels = scorer.image_processor(images=images, return_tensors="pt")["pixel_values"]
    with torch.no_grad():
        reference = scorer.model(input_ids=tokens["input_ids"], attention_mask=tokens["attention_mask"],
                                 pixel_values=pixels).logits_per_image
    assert np.allclose(matrix, reference.numpy(), atol=1e-4)
    probs = scorer.probabilities(files, texts)
    assert np.allclose(probs.sum(axis=1), 1.0)
    assert scorer.score([], texts).shape == (0, 3)


def test_missing_or_pickled_models_are_refused(tmp_path):
    from dvvln.llm.hub import ModelLoadError

    with pytest.raises(ModelLoadError, match="not a directory"):
        BlipCaptioner(tmp_path / "nope")
    (tmp_path / "config.json").write_text("{}")
    (tmp_path / "pytorch_model.bin").write_bytes(b"x")
    with pytest.raises(ModelLoadError, match="safetensors"):
        ClipScorer(tmp_path)
