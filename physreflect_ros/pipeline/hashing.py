"""Content hashes of the pipeline's inputs and outputs: files, folders, parameter files, the code."""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Iterable, Mapping
from fnmatch import fnmatch
from pathlib import Path

import yaml

_CHUNK = 1 << 20
# what the code hash covers: the package and what decides its dependencies and messages
CODE_GLOBS: tuple[str, ...] = ("physreflect_ros/**/*.py", "msg_defs/**/*", "constraints.txt", "requirements.txt",
                               "setup.py")


def file_sha256(path: Path) -> str:
    """sha256 of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def _ignored(rel: Path, ignore: Iterable[str]) -> bool:
    return any(fnmatch(part, pat) for part in rel.parts for pat in ignore)


def files_of(root: Path, path: str, ignore: Iterable[str] = ()) -> dict[str, str] | None:
    """{repo-relative path: sha256} of the file at path or of every file under the folder (None if absent).

    Names matching an ignore pattern (a file or any folder on its way) are left out: they are not
    committed or are rewritten by a resumed command (episodes.jsonl, train_state.pt).
    """
    ignore = tuple(ignore)
    p = Path(root) / path
    if p.is_file():
        return {path: file_sha256(p)}
    if not p.is_dir():
        return None
    out: dict[str, str] = {}
    for f in sorted(p.rglob("*")):
        if f.is_file() and not _ignored(f.relative_to(p), ignore):
            out[f.relative_to(root).as_posix()] = file_sha256(f)
    return out


def digest(files: Mapping[str, str], under: str) -> str:
    """One hash for a file (its own sha256) or a folder (of its files' relative paths and hashes)."""
    if set(files) == {under}:
        return files[under]
    prefix = under.rstrip("/") + "/"
    h = hashlib.sha256()
    for rel in sorted(files):
        if rel.startswith(prefix):
            h.update(f"{rel[len(prefix):]}\0{files[rel]}\n".encode())
    return "d" + h.hexdigest()[1:]  # a folder's hash never equals a file's


def subset(files: Mapping[str, str], path: str) -> dict[str, str]:
    """The entries of files at or under path."""
    prefix = path.rstrip("/") + "/"
    return {k: v for k, v in files.items() if k == path or k.startswith(prefix)}


def params_sha256(path: Path) -> str | None:
    """Hash of what a parameter file means; None if absent.

    Its parsed content: comments and key order do not count, nor does a retired Phase I option
    (core/phase1_config.RETIRED) written at the value the code now always uses, since training is
    the same with or without it.
    """
    p = Path(path)
    if not p.is_file():
        return None
    if p.suffix in (".yaml", ".yml", ".json"):
        try:
            doc = yaml.safe_load(p.read_text(encoding="utf-8"))
        except yaml.YAMLError:
            return file_sha256(p)
        if isinstance(doc, dict) and isinstance(doc.get("phase1"), dict):
            from physreflect_ros.core.errors import ConfigError
            from physreflect_ros.core.phase1_config import drop_retired

            # a retired option at another value stays in, and the hash differs
            with contextlib.suppress(ConfigError):
                doc = {**doc, "phase1": drop_retired(doc["phase1"], str(p))}
        canon = json.dumps(doc, sort_keys=True, separators=(",", ":"), default=str)
        return hashlib.sha256(canon.encode()).hexdigest()
    return file_sha256(p)


def code_sha256(root: Path, globs: Iterable[str] = CODE_GLOBS) -> str:
    """One hash of the package's sources, message definitions and pinned dependencies."""
    root = Path(root)
    h = hashlib.sha256()
    seen: set[Path] = set()
    for g in globs:
        for f in sorted(root.glob(g)):
            if f.is_file() and f not in seen and "__pycache__" not in f.parts:
                seen.add(f)
                h.update(f"{f.relative_to(root).as_posix()}\0{file_sha256(f)}\n".encode())
    return h.hexdigest()
