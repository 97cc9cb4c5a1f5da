"""Build a Controller from the committed checkpoints: the one place the in-process runner and the nodes load models.

Layout of a models directory (see models/README.md):
  <models_dir>/full/checkpoint.pt   trained with L_cyc: F, G, tau_E, tau_delta of every variant but -CT,
                                    and the policy of every variant
  <models_dir>/ct/checkpoint.pt     F and G trained without it (variant no_cycle_training, the -CT
                                    ablation): only its scorer and thresholds are used, so -CT differs
                                    from full in F and G alone, as the paper defines the ablation
A directory that itself holds checkpoint.pt is accepted as well (e.g. `collect --policy models/full`),
as long as its variant matches what was asked for.

torch runs on one thread here (torch.set_num_threads(1)): with the same seed every process then
computes the same candidates and energies, so the in-process runner and the ROS graph agree.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from physreflect_ros.core.checkpoint import CheckpointBundle, load_checkpoint
from physreflect_ros.core.controller import Controller, ExecutionConfig
from physreflect_ros.core.errors import CheckpointError
from physreflect_ros.core.reflection import Reflector
from physreflect_ros.core.state_spec import StateSpec

CHECKPOINT_NAME = "checkpoint.pt"
KINDS = ("full", "ct")


def checkpoint_path(models_dir: str | Path, kind: str) -> Path:
    """models_dir/<kind>/checkpoint.pt, or models_dir/checkpoint.pt when the directory is a model dir itself."""
    if kind not in KINDS:
        msg = f"checkpoint kind must be one of {KINDS}, got {kind!r}"
        raise CheckpointError(msg)
    root = Path(models_dir)
    nested = root / kind / CHECKPOINT_NAME
    if nested.is_file():
        return nested
    direct = root / CHECKPOINT_NAME
    if direct.is_file():
        return direct
    msg = f"no '{kind}' checkpoint under {root} (looked for {nested} and {direct})"
    raise CheckpointError(msg)


def _default_spec() -> StateSpec:
    from physreflect_ros.sim.perception import STATE_SPEC

    return STATE_SPEC


def load_bundle(models_dir: str | Path, kind: str, spec: StateSpec | None = None) -> CheckpointBundle:
    """The checkpoint of a kind ('full' or 'ct'); refuses another state layout or a variant mismatch."""
    return load_checkpoint(
        checkpoint_path(models_dir, kind), spec if spec is not None else _default_spec(), expected_variant=kind
    )


def set_single_thread() -> None:
    """One torch thread (determinism across processes, and the benchmark's one-core setting)."""
    import torch

    torch.set_num_threads(1)


def controller_from_bundle(
    bundle: CheckpointBundle, config: ExecutionConfig, reflector: Reflector | None = None, *, policy: Any = None
) -> Controller:
    """Controller over a loaded bundle (the bundle's policy unless another PolicyBackend is given)."""
    return Controller(
        policy if policy is not None else bundle.build_policy(),
        bundle.build_scorer(),
        config,
        spec=bundle.state_spec,
        tau_e=bundle.tau_e,
        tau_delta=bundle.tau_delta,
        reflector=reflector,
    )


def load_phase2(path: str | Path, spec: StateSpec) -> tuple[Reflector, Any]:
    """(LearnedReflector, guidance-conditioned policy or None) from `train phase2`'s output folder (or reflector.pt)."""
    from physreflect_ros.core.phase2 import LearnedReflector
    from physreflect_ros.core.phase2_training import POLICY_FILE, REFLECTOR_FILE, load_guided_policy

    root = Path(path)
    rfile = root if root.is_file() else root / REFLECTOR_FILE
    if not rfile.is_file():
        msg = f"no learned reflector at {rfile} (train one with `physreflect train phase2 --out {root}`)"
        raise CheckpointError(msg)
    pfile = rfile.parent / POLICY_FILE
    policy = load_guided_policy(pfile, spec) if pfile.is_file() else None
    return LearnedReflector(rfile, spec), policy


def load_controller(
    models_dir: str | Path,
    config: ExecutionConfig,
    reflector: Reflector | None = None,
    *,
    spec: StateSpec | None = None,
    policy: Any = None,
    reflector_path: str | Path | None = None,
) -> Controller:
    """Policy + scorer + tau_E + tau_delta of the checkpoint the variant needs (config.variant_cfg.checkpoint_kind).

    Every variant runs the same policy weights (controlled ablations): the 'full' checkpoint's policy,
    or, with reflector_path (a `train phase2` output folder) that holds a guidance-conditioned
    policy, that one, for every variant (base then runs it with no guidance). Variants that reflect
    also take the folder's LearnedReflector instead of the rule reflector. `policy` replaces both.
    """
    set_single_thread()
    kind = config.variant_cfg.checkpoint_kind
    bundle = load_bundle(models_dir, kind, spec)
    if reflector_path is not None:
        learned, guided = load_phase2(reflector_path, bundle.state_spec)
        if config.variant_cfg.reflection and reflector is None:
            reflector = learned
        if policy is None:
            policy = guided
    if policy is None and kind != "full":
        try:
            policy = load_bundle(models_dir, "full", spec).build_policy()
        except CheckpointError as exc:
            msg = f"variant {config.variant} runs the 'full' checkpoint's policy with its own F and G: {exc}"
            raise CheckpointError(msg) from None
    return controller_from_bundle(bundle, config, reflector, policy=policy)
