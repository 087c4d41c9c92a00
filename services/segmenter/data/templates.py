"""Caption templates for PhraseCut phrases, and the left/right swap used by flipping.

CLIPSeg-style wrappers ("a photo of a {}.") are applied to PhraseCut phrases at training time
so a model sees both bare referring expressions and the caption-like text CLIP was trained on.
UMD and workspace prompts come from the world's templates (``services.world.prompts``).
"""

from __future__ import annotations

import re

import numpy as np

from services.segmenter.data.sample import pick

#: Caption-like wrappers for a referring expression (CLIPSeg mixes such templates in training).
CAPTION_TEMPLATES: tuple[str, ...] = (
    "a photo of a {}.",
    "a photograph of a {}.",
    "an image of a {}.",
    "a cropped photo of a {}.",
    "a good photo of a {}.",
    "a close-up photo of a {}.",
    "a photo of the {}.",
    "there is a {} in the photo.",
    "{}.",
)


def caption_wrap(phrase: str, rng: np.random.Generator) -> str:
    """Wrap a referring expression in a random caption template, fixing "a"/"an"."""
    template = pick(rng, CAPTION_TEMPLATES)
    if phrase[:1].lower() in "aeiou":
        template = re.sub(r"\ba \{\}", "an {}", template)
    return template.format(phrase)


_LR = re.compile(r"\b(left|right|leftmost|rightmost)\b", re.IGNORECASE)
_SWAP = {"left": "right", "right": "left", "leftmost": "rightmost", "rightmost": "leftmost"}


def has_left_right(prompt: str) -> bool:
    """Whether the prompt uses a horizontal spatial word (so flipping changes its referent)."""
    return _LR.search(prompt) is not None


def swap_left_right(prompt: str) -> str:
    """Exchange left/right words, keeping capitalisation; "bright"/"upright" are left alone."""

    def repl(m: re.Match[str]) -> str:
        word = m.group(0)
        new = _SWAP[word.lower()]
        if word.isupper():
            return new.upper()
        if word[0].isupper():
            return new.capitalize()
        return new

    return _LR.sub(repl, prompt)
