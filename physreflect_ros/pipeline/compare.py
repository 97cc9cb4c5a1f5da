"""Is a rebuilt checkpoint the committed one? Everything it computes with must be bit-identical.

A checkpoint file also records how it was made (per-epoch wall times in its metrics), so two
files from the same recipe never match byte for byte. What must match exactly: every weight of
the policy, F and G, the normalization statistics, W_a, tau_E, tau_delta, the state layout and
the network and training configs (a config key the older file lacks counts as equal when the newer
one holds that key's default, i.e. the option did not exist yet and the code behaved as with it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

# how it was made, not what it computes with
IGNORED = frozenset({"metrics"})


def _walk(a: Any, b: Any, where: str, out: list[str], defaults: Mapping[str, Any]) -> None:
    import numpy as np
    import torch

    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        if not (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor)) or a.shape != b.shape \
                or a.dtype != b.dtype or not torch.equal(a, b):
            out.append(where)
        return
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        for k in sorted(set(a) | set(b), key=str):
            if where == "" and k in IGNORED:
                continue
            sub = f"{where}.{k}" if where else str(k)
            if k not in a or k not in b:
                present = b[k] if k in b else a[k]
                if where == "config" and k in defaults and present == defaults[k]:
                    continue  # an option added later, at the value that reproduces the older code
                out.append(f"{sub} (only in {'the rebuilt' if k in b else 'the committed'} file)")
                continue
            _walk(a[k], b[k], sub, out, defaults)
        return
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        if len(a) != len(b) or not np.array_equal(np.asarray(a, dtype=object), np.asarray(b, dtype=object)):
            out.append(where)
        return
    both_nan = isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)
    if a != b and not both_nan:
        out.append(where)


def checkpoint_differences(committed: Path, rebuilt: Path) -> list[str]:
    """What differs between two checkpoint files in what they compute with (empty: the same model)."""
    import dataclasses

    import torch

    from physreflect_ros.core.phase1_config import RETIRED
    from physreflect_ros.core.training import Phase1Config

    a = torch.load(committed, map_location="cpu", weights_only=True)
    b = torch.load(rebuilt, map_location="cpu", weights_only=True)
    # a retired key (core/phase1_config.RETIRED) at the value the code now always uses reads as absent
    defaults = {**RETIRED, **{k: list(v) if isinstance(v, tuple) else v
                              for k, v in dataclasses.asdict(Phase1Config()).items()}}
    out: list[str] = []
    _walk(a, b, "", out, defaults)
    return out


def compare_trees(committed_root: Path, rebuilt_root: Path, paths: list[str]) -> dict[str, list[str]]:
    """{checkpoint path: differences} for each path present under both roots."""
    out = {}
    for rel in paths:
        a, b = Path(committed_root) / rel, Path(rebuilt_root) / rel
        if a.is_file() and b.is_file():
            out[rel] = checkpoint_differences(a, b)
        else:
            out[rel] = [f"missing under {committed_root if not a.is_file() else rebuilt_root}"]
    return out
