"""Deterministic hashed bag-of-features instruction encoder (no vocabulary, no downloads).

Features per instruction: every lower-cased word, every character trigram of '#word#', and every
guidance token of the form '[name]' (e.g. '[reduce_force]' appended by the Reflector) kept whole.
Features are hashed with CRC32 (stable across processes, unlike Python's salted hash) into a fixed
number of buckets; words/trigrams and guidance tokens are pooled into two separate mean embeddings
so a single appended guidance token is not diluted by a long instruction.
"""

from __future__ import annotations

import re
import zlib
from collections.abc import Sequence

import torch
from torch import nn

_TOKEN = re.compile(r"\[[^\[\]\s]+\]|[a-z0-9_]+")


def tokenize(instruction: str) -> tuple[list[str], list[str]]:
    """Split an instruction into (words, guidance tokens like '[reduce_force]')."""
    words: list[str] = []
    guidance: list[str] = []
    for tok in _TOKEN.findall(instruction.lower()):
        (guidance if tok.startswith("[") else words).append(tok)
    return words, guidance


def _bucket(feature: str, n_buckets: int) -> int:
    return zlib.crc32(feature.encode("utf-8")) % n_buckets


def feature_ids(instruction: str, n_buckets: int) -> tuple[list[int], list[int]]:
    """Hashed bucket ids of the (word + trigram) features and of the guidance features."""
    words, guidance = tokenize(instruction)
    text: list[int] = []
    for w in words:
        text.append(_bucket("w:" + w, n_buckets))
        padded = f"#{w}#"
        text.extend(_bucket("c:" + padded[i : i + 3], n_buckets) for i in range(len(padded) - 2))
    return text, [_bucket("g:" + g, n_buckets) for g in guidance]


class HashedTextEncoder(nn.Module):
    """Maps instructions to a (N, 2*dim) embedding: [mean text features, mean guidance features]."""

    def __init__(self, dim: int = 64, n_buckets: int = 4096) -> None:
        super().__init__()
        self.dim = dim
        self.n_buckets = n_buckets
        self.text_bag = nn.EmbeddingBag(n_buckets, dim, mode="mean")
        self.guide_bag = nn.EmbeddingBag(n_buckets, dim, mode="mean")
        nn.init.normal_(self.text_bag.weight, std=0.5)
        nn.init.normal_(self.guide_bag.weight, std=0.5)
        self._cache: dict[str, tuple[list[int], list[int]]] = {}

    @property
    def out_dim(self) -> int:
        """Width of the returned embedding."""
        return 2 * self.dim

    def _ids(self, instruction: str) -> tuple[list[int], list[int]]:
        hit = self._cache.get(instruction)
        if hit is None:
            hit = feature_ids(instruction, self.n_buckets)
            if len(self._cache) < 10000:  # bound the memo: instructions at runtime are few but unbounded
                self._cache[instruction] = hit
        return hit

    def forward(self, instructions: Sequence[str]) -> torch.Tensor:
        """Embed a batch of instruction strings."""
        dev = self.text_bag.weight.device
        t_ids: list[int] = []
        t_off: list[int] = []
        g_ids: list[int] = []
        g_off: list[int] = []
        for ins in instructions:
            t, g = self._ids(ins)
            t_off.append(len(t_ids))
            t_ids.extend(t)
            g_off.append(len(g_ids))
            g_ids.extend(g)
        # an empty bag pools to zeros in EmbeddingBag(mode="mean"): "no guidance" is the zero vector
        text = self.text_bag(
            torch.tensor(t_ids, dtype=torch.long, device=dev), torch.tensor(t_off, dtype=torch.long, device=dev)
        )
        guide = self.guide_bag(
            torch.tensor(g_ids, dtype=torch.long, device=dev), torch.tensor(g_off, dtype=torch.long, device=dev)
        )
        return torch.cat((text, guide), dim=-1)
