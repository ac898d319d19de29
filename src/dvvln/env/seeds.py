"""Seeds that every process derives alike: the SHA-256 of a text, cut to an integer.

A random draw is seeded from the run's seed and the draw's names, never from global
random state, so a result does not depend on batch composition, order or process.
Each caller names its draw by its own text (which fixes the numbers it has measured);
this module is the one place that turns such a text into a seed.
"""

from __future__ import annotations

import hashlib


def digest_seed(text: str, byteorder: str = "little", bits: int = 64) -> int:
    """The first 8 bytes of the SHA-256 of ``text`` (UTF-8) read as an integer in
    ``byteorder``, keeping its low ``bits`` bits."""
    value = int.from_bytes(hashlib.sha256(text.encode("utf-8")).digest()[:8], byteorder)
    return value & ((1 << bits) - 1)


def derive_seed(seed: int, *parts: object) -> int:
    """A 63-bit seed for one named draw of a run (its seed and the draw's parts)."""
    return digest_seed(":".join(str(p) for p in (seed, *parts)), bits=63)
