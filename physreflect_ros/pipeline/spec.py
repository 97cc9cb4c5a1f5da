"""The pipeline's declaration (params/pipeline.yaml): stages in order, each a command with its inputs and outputs."""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import yaml

from physreflect_ros.core.errors import ConfigError

DEFAULT_SPEC = Path("params/pipeline.yaml")
DEFAULT_LOCK = Path("params/pipeline.lock.json")
_NAME = re.compile(r"^[a-z][a-z0-9_]*$")
_STAGE_KEYS = {"name", "about", "cmd", "deps", "params", "outs", "local"}


@dataclass(frozen=True)
class Stage:
    """One step of the pipeline: a `physreflect` command, what it reads and what it writes.

    deps: files or folders it reads (another stage's output, or committed files such as a bag);
    params: parameter files whose parsed content is part of its identity (comments do not count);
    outs: what it writes that is committed (models/, results/); local: what it writes that is not
    (data/, bags/: rebuilt when a later stage needs it and it is absent).
    """

    name: str
    cmd: str
    about: str = ""
    deps: tuple[str, ...] = ()
    params: tuple[str, ...] = ()
    outs: tuple[str, ...] = ()
    local: tuple[str, ...] = ()

    @property
    def argv(self) -> list[str]:
        """The command split like a shell would, without the leading `physreflect`."""
        return shlex.split(self.cmd)[1:]

    @property
    def writes(self) -> tuple[str, ...]:
        """Every path it writes, committed first."""
        return self.outs + self.local


@dataclass(frozen=True)
class Pipeline:
    """The stages in run order, and the file names never hashed inside an output folder."""

    stages: tuple[Stage, ...]
    ignore: tuple[str, ...] = ()
    source: str = ""

    def stage(self, name: str) -> Stage:
        """The stage called name (ConfigError naming the known ones otherwise)."""
        for s in self.stages:
            if s.name == name:
                return s
        msg = f"no stage {name!r} in {self.source or 'the pipeline'}; stages: {', '.join(s.name for s in self.stages)}"
        raise ConfigError(msg)

    def producer(self, path: str) -> tuple[Stage, str] | None:
        """The stage that writes path (or a folder holding it), with the output path that covers it."""
        p = PurePosixPath(path)
        for s in self.stages:
            for w in s.writes:
                wp = PurePosixPath(w)
                if p == wp or wp in p.parents:
                    return s, w
        return None

    def downstream(self, name: str) -> list[str]:
        """Stages that read, directly or through others, what name writes (name first)."""
        out = [name]
        for s in self.stages:
            if s.name in out:
                continue
            for d in s.deps:
                hit = self.producer(d)
                if hit is not None and hit[0].name in out:
                    out.append(s.name)
                    break
        return out


def _paths(raw: Any, key: str, where: str) -> tuple[str, ...]:
    if raw is None:
        return ()
    if isinstance(raw, str):
        raw = [raw]
    if not isinstance(raw, list) or not all(isinstance(x, str) and x.strip() for x in raw):
        msg = f"{where}: {key} must be a list of paths, got {raw!r}"
        raise ConfigError(msg)
    out = []
    for x in raw:
        p = PurePosixPath(x.strip())
        if p.is_absolute() or ".." in p.parts:
            msg = f"{where}: {key} path {x!r} must be relative to the repository, without '..'"
            raise ConfigError(msg)
        out.append(str(p))
    return tuple(out)


def parse(doc: Any, source: str = "") -> Pipeline:
    """A Pipeline from the parsed YAML, refusing unknown keys, duplicate names and outputs, and forward references."""
    where = source or "pipeline"
    if not isinstance(doc, dict) or not isinstance(doc.get("stages"), list) or not doc["stages"]:
        msg = f"{where}: expected a mapping with a non-empty list 'stages'"
        raise ConfigError(msg)
    unknown = set(doc) - {"version", "ignore", "stages"}
    if unknown:
        msg = f"{where}: unknown top-level key(s) {sorted(unknown)}; known: version, ignore, stages"
        raise ConfigError(msg)
    ignore = _paths(doc.get("ignore"), "ignore", where)
    stages: list[Stage] = []
    for i, raw in enumerate(doc["stages"]):
        at = f"{where}: stage {i + 1}"
        if not isinstance(raw, dict):
            msg = f"{at}: expected a mapping, got {raw!r}"
            raise ConfigError(msg)
        bad = set(raw) - _STAGE_KEYS
        if bad:
            msg = f"{at}: unknown key(s) {sorted(bad)}; known: {sorted(_STAGE_KEYS)}"
            raise ConfigError(msg)
        name = raw.get("name")
        if not isinstance(name, str) or not _NAME.match(name):
            msg = f"{at}: name must be lower_snake_case, got {name!r}"
            raise ConfigError(msg)
        at = f"{where}: stage {name}"
        cmd = raw.get("cmd")
        if not isinstance(cmd, str) or not cmd.strip():
            msg = f"{at}: cmd must be a command line"
            raise ConfigError(msg)
        try:
            words = shlex.split(cmd)
        except ValueError as exc:
            msg = f"{at}: cmd does not parse ({exc})"
            raise ConfigError(msg) from None
        if not words or words[0] != "physreflect" or len(words) < 2:
            msg = f"{at}: cmd must be a physreflect command (`physreflect <subcommand> ...`), got {cmd!r}"
            raise ConfigError(msg)
        st = Stage(name, " ".join(cmd.split()), str(raw.get("about", "") or ""),
                   _paths(raw.get("deps"), "deps", at), _paths(raw.get("params"), "params", at),
                   _paths(raw.get("outs"), "outs", at), _paths(raw.get("local"), "local", at))
        if not st.writes:
            msg = f"{at}: a stage must write something (outs or local)"
            raise ConfigError(msg)
        stages.append(st)
    names = [s.name for s in stages]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        msg = f"{where}: duplicate stage name(s) {dup}"
        raise ConfigError(msg)
    pipe = Pipeline(tuple(stages), ignore, source)
    seen: dict[str, str] = {}
    for s in stages:
        for w in s.writes:
            wp = PurePosixPath(w)
            for other, owner in seen.items():
                op = PurePosixPath(other)
                if wp == op or op in wp.parents or wp in op.parents:
                    msg = f"{where}: {s.name} writes {w}, which overlaps {other} written by {owner}"
                    raise ConfigError(msg)
            seen[w] = s.name
    for i, s in enumerate(stages):
        for d in s.deps:
            hit = pipe.producer(d)
            if hit is None:
                continue
            if hit[0].name == s.name:
                msg = f"{where}: {s.name} reads {d}, which it writes itself"
                raise ConfigError(msg)
            if names.index(hit[0].name) > i:
                msg = f"{where}: {s.name} reads {d}, written by the later stage {hit[0].name}; order the stages"
                raise ConfigError(msg)
    return pipe


def load(path: Path = DEFAULT_SPEC) -> Pipeline:
    """Read and check a pipeline file."""
    try:
        doc = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        msg = f"pipeline file {path} not found"
        raise ConfigError(msg) from None
    except yaml.YAMLError as exc:
        msg = f"{path}: not valid YAML ({exc})"
        raise ConfigError(msg) from None
    return parse(doc, str(path))
