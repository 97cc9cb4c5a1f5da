"""make_backend, the node's parameter declarations, the CLI overrides and the controller's image path agree."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np
import pytest

from physreflect_ros.policies.errors import PolicyConfigError
from physreflect_ros.policies.remote import BACKENDS, PolicyServerError, RemoteConfig, RemotePolicy, make_backend
from physreflect_ros.policies.remote.actions import COMMAND_HIGH, COMMAND_LOW


def test_builtin_is_the_checkpoint_policy_and_unknown_names_are_refused() -> None:
    assert make_backend("builtin", {}) is None
    with pytest.raises(PolicyConfigError, match="policy_backend must be one of"):
        make_backend("tensorrt", {})


@pytest.mark.parametrize("name", BACKENDS[1:])
def test_every_server_backend_builds_from_the_node_defaults(name: str) -> None:
    from physreflect_ros.nodes.policy_sampler import PARAMS

    b = make_backend(name, {p.name: p.default for p in PARAMS})
    assert isinstance(b, RemotePolicy) and b.action_dim == 7 and b.default_k == 16 and b.default_horizon == 8
    assert b.health()["state"] == "closed" and b.image_size == 256


def test_node_parameter_defaults_match_remote_config() -> None:
    from physreflect_ros.nodes.policy_sampler import PARAMS

    declared = {p.name: p for p in PARAMS}
    for f in dataclasses.fields(RemoteConfig):
        assert f.name in declared, f"RemoteConfig.{f.name} is not a policy_sampler parameter"
        assert declared[f.name].default == f.default, (f.name, declared[f.name].default, f.default)
        assert type(declared[f.name].default) is type(f.default), f.name
    assert tuple(declared["policy_backend"].choices or ()) == BACKENDS


def test_command_bounds_are_the_arm_drivers() -> None:
    from physreflect_ros.nodes.arm_driver import ACTION_LIMIT

    # within the driver's float64 check once the float32 message arrives, and no tighter than needed
    hi, lo = COMMAND_HIGH[:6].astype(np.float64), COMMAND_LOW[:6].astype(np.float64)
    assert np.all(hi <= ACTION_LIMIT) and np.all(lo >= -ACTION_LIMIT)
    np.testing.assert_allclose(hi, ACTION_LIMIT, rtol=1e-6)
    np.testing.assert_allclose(lo, -ACTION_LIMIT, rtol=1e-6)
    assert (COMMAND_LOW[6], COMMAND_HIGH[6]) == (0.0, 1.0)


def test_cli_policy_options_become_overrides() -> None:
    from physreflect_ros.cli.run import POLICIES, policy_overrides
    from physreflect_ros.graph.specs import graph_specs

    assert POLICIES == BACKENDS
    assert policy_overrides(None, None) == {}
    assert policy_overrides("builtin", None) == {"policy_sampler": {"policy_backend": "builtin"}}
    ov = policy_overrides("openvla", "http://127.0.0.1:8000", 4.0)
    assert ov == {"policy_sampler": {"policy_backend": "openvla", "policy_url": "http://127.0.0.1:8000"},
                  "arm_driver": {"camera_rate_hz": 4.0, "camera_size": 256}}
    specs = {s.name: s for s in graph_specs(task="drawer_cycle", overrides=ov)}
    assert "policy_url:=http://127.0.0.1:8000" in specs["policy_sampler"].command()
    assert "camera_rate_hz:=4.0" in specs["arm_driver"].command()


def test_cli_parses_policy_options() -> None:
    import argparse

    from physreflect_ros.cli.run import add_graph_arguments, policy_args

    p = argparse.ArgumentParser()
    add_graph_arguments(p)
    args = p.parse_args(["--policy", "openvla_oft", "--policy-url", "http://127.0.0.1:8777"])
    assert policy_args(args) == ("openvla_oft", "http://127.0.0.1:8777", None)
    assert policy_args(argparse.Namespace()) == (None, None, None)  # demo builds its own Namespace
    with pytest.raises(SystemExit):
        p.parse_args(["--policy", "gpt"])


class Recorder:
    """A PolicyBackend stub that records the images it was given."""

    action_dim, default_k, default_horizon = 7, 2, 3

    def __init__(self) -> None:
        self.seen: list[Any] = []

    def sample(self, state: np.ndarray, instruction: str, *, k: int, horizon: int, temperature: float = 1.0,
               images: Mapping[str, np.ndarray] | None = None, rng: np.random.Generator | None = None) -> np.ndarray:
        self.seen.append(images)
        return np.zeros((k, horizon, 7), np.float32)

    def reset(self) -> None:
        pass


class OldPolicy(Recorder):
    """A policy written before images existed: no `images` keyword."""

    def sample(self, state: np.ndarray, instruction: str, *, k: int, horizon: int,  # type: ignore[override]
               temperature: float = 1.0, rng: np.random.Generator | None = None) -> np.ndarray:
        return np.zeros((k, horizon, 7), np.float32)


def test_controller_passes_images_only_when_there_are_some() -> None:
    from physreflect_ros.core.controller import Controller, ExecutionConfig
    from physreflect_ros.sim.perception import STATE_SPEC

    for policy in (Recorder(), OldPolicy()):
        ctrl = Controller(policy, None, ExecutionConfig(variant="base"), spec=STATE_SPEC)
        req = ctrl.sample_request(0, 0)
        state = np.zeros(STATE_SPEC.dim, np.float32)
        assert ctrl.sample(state, req).shape == (1, 8, 7)
        if isinstance(policy, OldPolicy):
            continue
        frame = {"overhead": np.zeros((4, 4, 3), np.uint8)}
        ctrl.sample(state, req, images=frame)
        assert policy.seen == [None, frame]


class NaNServer:
    action_dim, default_horizon = 7, 2
    image_keys = ()
    image_size = 256
    clipped = 0

    class client:
        url = "http://127.0.0.1:1"

    def sample(self, state: Any, instruction: str, **kw: Any) -> np.ndarray:
        return np.full((kw["k"], kw["horizon"], 7), np.nan, np.float32)

    def reset(self) -> None:
        pass


def test_remote_policy_refuses_nan_and_wrong_shapes_whatever_produced_them() -> None:
    bad = RemotePolicy("http", NaNServer(), NaNServer())  # type: ignore[arg-type]
    with pytest.raises(PolicyServerError, match="NaN"):
        bad.sample(np.zeros(3), "x", k=2, horizon=2)
    with pytest.raises(PolicyServerError, match=r"shape \(3, 2, 7\), expected \(4, 2, 7\)"):
        RemotePolicy("http", _Shape(), NaNServer()).sample(np.zeros(3), "x", k=4, horizon=2)  # type: ignore[arg-type]


class _Shape(NaNServer):
    def sample(self, state: Any, instruction: str, **kw: Any) -> np.ndarray:
        return np.zeros((3, kw["horizon"], 7), np.float32)


@pytest.mark.parametrize(("yaml_params", "needle"), [
    ('policy_backend: "openvla"\n    policy_url: "file:///etc/passwd"', "policy server URL"),
    ("policy_backend: \"http\"\n    http_request_template: '{\"x\": \"${nope}\"}'", r"unknown placeholder ${nope}"),
    ('policy_backend: "tensorrt"', "policy_backend"),
])
def test_a_bad_backend_setting_stops_the_sampler_with_exit_2_naming_it(yaml_params: str, needle: str,
                                                                        tmp_path: Any, ros_environ: dict) -> None:
    import subprocess
    import sys

    f = tmp_path / "bad.yaml"
    f.write_text(f"policy_sampler:\n  ros__parameters:\n    {yaml_params}\n")
    proc = subprocess.run([sys.executable, "-m", "physreflect_ros.nodes.policy_sampler", "--ros-args",
                           "--params-file", str(f)], env=ros_environ, capture_output=True, text=True, timeout=60,
                          check=False)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert needle in proc.stderr and "Traceback" not in proc.stderr, proc.stderr[-2000:]
