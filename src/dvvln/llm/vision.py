"""Vision-to-text for users who have panorama images, and image-text matching.

The navigator is language-only: it reads captions. Users with their own images
turn each viewpoint's 36 discretized views (12 headings x 3 elevations, files
named ``<scan>_<vp>_<ix>.jpg|png``) into the NavCoT caption layout with a
BLIP-family captioner, and score images against texts (e.g. instruction entities
against the next ground-truth view, for Prediction labels) with a CLIP-family
model. Model paths are local directories; nothing is downloaded.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from dvvln.llm.hub import ModelLoadError, offline_hub, resolve_device, resolve_dtype

VIEWS_PER_PANORAMA = 36
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
_VIEW_NAME = re.compile(r"^(?P<scan>[^_/]+)_(?P<vp>[^_/]+)_(?P<ix>\d+)$")


def _check_model_dir(path: str | Path) -> Path:
    path = Path(path)
    if not path.is_dir():
        raise ModelLoadError(f"model {path}: not a directory")
    if not (path / "config.json").is_file():
        raise ModelLoadError(f"model {path}: missing config.json")
    if not any(p.suffix == ".safetensors" for p in path.iterdir()):
        raise ModelLoadError(
            f"model {path}: no *.safetensors weights (pickled .bin checkpoints are refused)"
        )
    return path


def _open_images(images: Sequence) -> list:
    from PIL import Image

    opened = []
    for item in images:
        if isinstance(item, (str, os.PathLike)):
            try:
                with Image.open(item) as image:
                    opened.append(image.convert("RGB"))
            except OSError as error:
                raise ValueError(f"image {item}: cannot be read ({error})") from error
        else:
            opened.append(item.convert("RGB"))
    return opened


class BlipCaptioner:
    """Captions images with a local BlipForConditionalGeneration checkpoint.

    ``prompt`` (e.g. "a photo of") conditions the decoder, and is removed from the
    returned captions. Decoding is greedy or beam search, so captions are
    deterministic."""

    def __init__(
        self,
        model_path: str | Path,
        device: str = "auto",
        dtype: str = "fp32",
        prompt: Optional[str] = None,
        max_new_tokens: int = 30,
        num_beams: int = 1,
        batch_size: int = 12,
    ) -> None:
        from transformers import AutoProcessor, BlipForConditionalGeneration

        path = _check_model_dir(model_path)
        self.device = resolve_device(device)
        with offline_hub():
            self.processor = AutoProcessor.from_pretrained(str(path))
            self.model = BlipForConditionalGeneration.from_pretrained(
                str(path), dtype=resolve_dtype(dtype, self.device), use_safetensors=True
            )
        self.model.to(self.device).eval()
        self.model_path = path
        self.prompt = prompt
        self.max_new_tokens = max_new_tokens
        self.num_beams = num_beams
        self.batch_size = max(1, batch_size)

    @torch.inference_mode()
    def caption(self, images: Sequence) -> list[str]:
        """One caption per image (PIL images or file paths)."""
        opened = _open_images(images)
        captions: list[str] = []
        for start in range(0, len(opened), self.batch_size):
            batch = opened[start : start + self.batch_size]
            if self.prompt:
                inputs = self.processor(images=batch, text=[self.prompt] * len(batch), return_tensors="pt")
            else:
                inputs = self.processor(images=batch, return_tensors="pt")
            inputs = {k: v.to(self.device) for k, v in inputs.items()}
            inputs["pixel_values"] = inputs["pixel_values"].to(self.model.dtype)
            output = self.model.generate(
                **inputs, max_new_tokens=self.max_new_tokens, num_beams=self.num_beams, do_sample=False
            )
            for text in self.processor.batch_decode(output, skip_special_tokens=True):
                text = " ".join(text.split())
                if self.prompt and text.lower().startswith(self.prompt.lower()):
                    text = text[len(self.prompt) :].strip()
                captions.append(text)
        return captions


@dataclass
class PanoramaViews:
    """The 36 view files of one viewpoint, ordered by view index."""

    scan: str
    viewpoint: str
    files: dict[int, Path] = field(default_factory=dict)

    def missing(self, views: int = VIEWS_PER_PANORAMA) -> list[int]:
        return [ix for ix in range(views) if ix not in self.files]


def find_panoramas(images_dir: str | Path, views: int = VIEWS_PER_PANORAMA) -> list[PanoramaViews]:
    """Group ``<scan>_<vp>_<ix>.<jpg|png>`` files (searched recursively) by viewpoint.

    A viewpoint with missing or out-of-range views, or the same view twice, is an
    error naming the viewpoint and the views involved."""
    images_dir = Path(images_dir)
    if not images_dir.is_dir():
        raise FileNotFoundError(f"images directory {images_dir} does not exist")
    groups: dict[tuple[str, str], PanoramaViews] = {}
    for path in sorted(images_dir.rglob("*")):
        if path.suffix.lower() not in IMAGE_SUFFIXES or not path.is_file():
            continue
        match = _VIEW_NAME.match(path.stem)
        if match is None:
            continue
        scan, viewpoint, ix = match["scan"], match["vp"], int(match["ix"])
        group = groups.setdefault((scan, viewpoint), PanoramaViews(scan, viewpoint))
        if ix >= views:
            raise ValueError(f"{path}: view index {ix} is out of range 0..{views - 1}")
        if ix in group.files:
            raise ValueError(f"{path}: view {ix} of {scan}/{viewpoint} also given as {group.files[ix]}")
        group.files[ix] = path
    for group in groups.values():
        missing = group.missing(views)
        if missing:
            raise ValueError(
                f"{images_dir}: viewpoint {group.scan}/{group.viewpoint} lacks views {missing} "
                f"(need {views} files named {group.scan}_{group.viewpoint}_<0..{views - 1}>.jpg|png)"
            )
    return [groups[key] for key in sorted(groups)]


def navcot_caption_path(out_dir: str | Path, scan: str, viewpoint: str) -> Path:
    return Path(out_dir) / scan / viewpoint / f"{scan}_{viewpoint}.json"


def _write_json_atomic(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "w") as stream:
            json.dump(data, stream, indent=1)
            stream.write("\n")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def caption_panoramas(
    captioner: BlipCaptioner,
    images_dir: str | Path,
    out_dir: str | Path,
    overwrite: bool = False,
    views: int = VIEWS_PER_PANORAMA,
    progress=None,
) -> dict[str, int]:
    """Caption every viewpoint under ``images_dir`` into the NavCoT layout
    ``<out>/<scan>/<vp>/<scan>_<vp>.json`` keyed ``"<scan>_<vp>_<ix>"``.

    Existing files are kept unless ``overwrite`` (so an interrupted run resumes);
    each file is written atomically. Returns counts of written/skipped viewpoints."""
    panoramas = find_panoramas(images_dir, views)
    written = skipped = 0
    for number, pano in enumerate(panoramas):
        target = navcot_caption_path(out_dir, pano.scan, pano.viewpoint)
        if target.is_file() and not overwrite:
            skipped += 1
            continue
        order = sorted(pano.files)
        texts = captioner.caption([pano.files[ix] for ix in order])
        data = {f"{pano.scan}_{pano.viewpoint}_{ix}": text for ix, text in zip(order, texts)}
        _write_json_atomic(target, data)
        written += 1
        if progress is not None:
            progress(number + 1, len(panoramas), target)
    return {"viewpoints": len(panoramas), "written": written, "skipped": skipped}


class ClipScorer:
    """Image-text similarity with a local CLIPModel checkpoint.

    ``score`` returns CLIP's logits (cosine similarity x learned scale), shape
    (images, texts); ``probabilities`` normalises over the texts per image."""

    def __init__(self, model_path: str | Path, device: str = "auto", dtype: str = "fp32", batch_size: int = 32):
        from transformers import AutoImageProcessor, AutoTokenizer, CLIPModel

        path = _check_model_dir(model_path)
        self.device = resolve_device(device)
        with offline_hub():
            self.tokenizer = AutoTokenizer.from_pretrained(str(path))
            self.image_processor = AutoImageProcessor.from_pretrained(str(path))
            self.model = CLIPModel.from_pretrained(
                str(path), dtype=resolve_dtype(dtype, self.device), use_safetensors=True
            )
        self.model.to(self.device).eval()
        self.batch_size = max(1, batch_size)
        self.max_length = int(self.model.config.text_config.max_position_embeddings)

    @torch.inference_mode()
    def image_embeddings(self, images: Sequence) -> torch.Tensor:
        opened = _open_images(images)
        chunks = []
        for start in range(0, len(opened), self.batch_size):
            pixels = self.image_processor(images=opened[start : start + self.batch_size], return_tensors="pt")
            values = pixels["pixel_values"].to(self.device, self.model.dtype)
            features = self.model.get_image_features(pixel_values=values)
            features = getattr(features, "pooler_output", features)
            chunks.append(torch.nn.functional.normalize(features.float(), dim=-1))
        return torch.cat(chunks) if chunks else torch.zeros(0, self.model.config.projection_dim)

    @torch.inference_mode()
    def text_embeddings(self, texts: Sequence[str]) -> torch.Tensor:
        chunks = []
        for start in range(0, len(texts), self.batch_size):
            tokens = self.tokenizer(
                list(texts[start : start + self.batch_size]),
                padding=True,
                truncation=True,
                max_length=self.max_length,
                return_tensors="pt",
            )
            tokens = {k: v.to(self.device) for k, v in tokens.items() if k in ("input_ids", "attention_mask")}
            features = self.model.get_text_features(**tokens)
            features = getattr(features, "pooler_output", features)
            chunks.append(torch.nn.functional.normalize(features.float(), dim=-1))
        return torch.cat(chunks) if chunks else torch.zeros(0, self.model.config.projection_dim)

    def score(self, images: Sequence, texts: Sequence[str]) -> np.ndarray:
        """(len(images), len(texts)) matrix of scaled cosine similarities."""
        if not images or not texts:
            return np.zeros((len(images), len(texts)), dtype=np.float32)
        image = self.image_embeddings(images)
        text = self.text_embeddings(texts)
        scale = float(self.model.logit_scale.detach().exp())
        return (scale * image @ text.T).cpu().numpy()

    def probabilities(self, images: Sequence, texts: Sequence[str]) -> np.ndarray:
        logits = self.score(images, texts)
        if logits.size == 0:
            return logits
        logits = logits - logits.max(axis=1, keepdims=True)
        weights = np.exp(logits)
        return weights / weights.sum(axis=1, keepdims=True)


def _tiny_vision_config(image_size: int) -> dict:
    """The 2-layer, 32-wide vision tower shared by the tiny BLIP and CLIP test models."""
    return dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                image_size=image_size, patch_size=8, projection_dim=32)


def build_tiny_blip(out_dir: str | Path, seed: int = 0, image_size: int = 32) -> Path:
    """A random, tiny BLIP captioner (+ processor) saved as safetensors: for tests
    and demos of the captioning path without a download."""
    from transformers import (
        BlipConfig,
        BlipForConditionalGeneration,
        BlipImageProcessor,
        BlipProcessor,
    )

    tokenizer = _tiny_wordpiece_tokenizer()
    text = dict(
        vocab_size=len(tokenizer),
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        max_position_embeddings=64,
        bos_token_id=tokenizer.convert_tokens_to_ids("[DEC]"),
        pad_token_id=tokenizer.pad_token_id,
        eos_token_id=tokenizer.sep_token_id,
        sep_token_id=tokenizer.sep_token_id,
        encoder_hidden_size=32,
    )
    vision = _tiny_vision_config(image_size)
    config = BlipConfig(text_config=text, vision_config=vision, projection_dim=32)
    model = _seeded(lambda: _peaked(BlipForConditionalGeneration(config)), seed)
    # Keep the random decoder off special tokens so captions are words ([SEP] ends them).
    with torch.no_grad():
        bias = model.text_decoder.cls.predictions.bias
        for token in tokenizer.all_special_ids:
            bias[token] = -1e4
        bias[tokenizer.sep_token_id] = -4.0
    processor = BlipProcessor(
        image_processor=BlipImageProcessor(size={"height": image_size, "width": image_size}),
        tokenizer=tokenizer,
    )
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(str(out_dir), safe_serialization=True)
    processor.save_pretrained(str(out_dir))
    return out_dir


def build_tiny_clip(out_dir: str | Path, seed: int = 0, image_size: int = 32) -> Path:
    """A random, tiny CLIP model (+ tokenizer and image processor) saved as safetensors."""
    from transformers import CLIPConfig, CLIPImageProcessor, CLIPModel

    from dvvln.llm.tiny import build_tiny_tokenizer

    tokenizer = build_tiny_tokenizer()
    # CLIP pools the text at the EOS token, so every text must end with one.
    from tokenizers import processors

    core = tokenizer.backend_tokenizer
    core.post_processor = processors.TemplateProcessing(
        single=f"{tokenizer.bos_token} $A {tokenizer.eos_token}",
        special_tokens=[(tokenizer.bos_token, tokenizer.bos_token_id), (tokenizer.eos_token, tokenizer.eos_token_id)],
    )
    tokenizer.padding_side = "right"
    text = dict(
        vocab_size=len(tokenizer),
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        max_position_embeddings=64,
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
        pad_token_id=tokenizer.pad_token_id,
        projection_dim=32,
    )
    vision = _tiny_vision_config(image_size)
    config = CLIPConfig(text_config=text, vision_config=vision, projection_dim=32)
    model = _seeded(lambda: _peaked(CLIPModel(config)), seed)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(str(out_dir), safe_serialization=True)
    tokenizer.save_pretrained(str(out_dir))
    CLIPImageProcessor(
        size={"shortest_edge": image_size}, crop_size={"height": image_size, "width": image_size}
    ).save_pretrained(str(out_dir))
    return out_dir


def _peaked(model):
    """Larger random weights: outputs then depend visibly on the input image."""
    with torch.no_grad():
        for name, param in model.named_parameters():
            if param.dim() >= 2 and "embeddings" not in name:
                param.normal_(0.0, 0.3)
    return model


def _seeded(factory, seed: int):
    state = torch.random.get_rng_state()
    try:
        torch.manual_seed(seed)
        return factory()
    finally:
        torch.random.set_rng_state(state)


_WORDS = (
    "a an the of with and in on to room kitchen hallway bedroom bathroom stairs door window "
    "table chair sofa bed plant lamp floor wall painting picture white wooden red large small "
    "view living dining open glass rug ceiling photo there is are two"
).split()


def _tiny_wordpiece_tokenizer():
    from transformers import BertTokenizerFast

    with tempfile.TemporaryDirectory() as scratch:
        vocab = Path(scratch) / "vocab.txt"
        specials = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", "[DEC]"]
        letters = [chr(c) for c in range(ord("a"), ord("z") + 1)]
        pieces = ["##" + letter for letter in letters]
        vocab.write_text("\n".join(specials + _WORDS + letters + pieces + [".", ","]) + "\n")
        tokenizer = BertTokenizerFast(str(vocab), do_lower_case=True)
        tokenizer.add_special_tokens({"bos_token": "[DEC]"})
    return tokenizer
