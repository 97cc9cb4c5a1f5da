"""OpenVLA, OpenVLA-OFT and generic HTTP backends against local fake servers: protocol, conversion,
K-candidate strategy, and that a bad reply never becomes an action."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fake_policy_server import FakePolicyServer, free_port

from physreflect_ros.policies.base import PolicyBackend
from physreflect_ros.policies.errors import PolicyConfigError, PolicyInputError
from physreflect_ros.policies.remote import PolicyServerError, RemotePolicy, jsonnumpy, make_backend
from physreflect_ros.policies.remote.actions import COMMAND_HIGH, COMMAND_LOW
from physreflect_ros.policies.remote.openvla_oft import proprio_vector, rotvec_from_rot6
from physreflect_ros.sim.perception import STATE_SPEC

RNG = np.random.default_rng(0)
STATE = RNG.normal(0, 0.1, STATE_SPEC.dim).astype(np.float32)
R0 = np.eye(3)
STATE[STATE_SPEC.block("ee_rot6")] = np.concatenate([R0[:, 0], R0[:, 1]])
IMAGE = RNG.integers(0, 256, (128, 128, 3)).astype(np.uint8)
IMAGES = {"overhead": IMAGE}


def backend(name: str, url: str, **kw: Any) -> RemotePolicy:
    params = {"policy_url": url, "policy_timeout_s": 3.0, "policy_retries": 0, "policy_backoff_s": 0.0, "k": 16,
              "horizon": 8, **kw}
    b = make_backend(name, params)
    assert b is not None
    return b


def sample(b: RemotePolicy, *, k: int = 16, horizon: int = 8, seed: int = 0, images: Any = IMAGES) -> np.ndarray:
    return b.sample(STATE, "open the drawer", k=k, horizon=horizon, images=images, rng=np.random.default_rng(seed))


# OpenVLA ------------------------------------------------------------------------------------------
def test_openvla_request_is_the_deploy_protocol() -> None:
    with FakePolicyServer() as srv:
        sample(backend("openvla", srv.url, unnorm_key="bridge_orig"))
        sample(backend("openvla", srv.url))
    req, req_no_key = srv.requests
    assert srv.paths == ["/act", "/act"]
    assert set(req) == {"image", "instruction", "unnorm_key"} and req["unnorm_key"] == "bridge_orig"
    assert set(req_no_key) == {"image", "instruction"}  # '' = let the server use its default statistics
    assert req["image"].shape == (256, 256, 3) and req["image"].dtype == np.uint8
    assert req["instruction"] == "open the drawer"
    # the 128x128 frame was upsampled, not replaced: mean colour survives
    assert abs(float(req["image"].mean()) - float(IMAGE.mean())) < 1.0


def test_openvla_action_becomes_our_convention_and_k_perturbed_candidates() -> None:
    with FakePolicyServer(action=[0.01, -0.02, 0.005, 0.0, 0.0, 0.1, 1.0]) as srv:
        b = backend("openvla", srv.url)
        cands = sample(b)
    assert isinstance(b, PolicyBackend)
    assert cands.shape == (16, 8, 7) and cands.dtype == np.float32
    # candidate 0 is the nominal: the action held for H steps; OpenVLA's 1 = open is our 0
    np.testing.assert_allclose(cands[0], np.tile([0.01, -0.02, 0.005, 0.0, 0.0, 0.1, 0.0], (8, 1)), atol=1e-7)
    assert np.all(cands >= COMMAND_LOW) and np.all(cands <= COMMAND_HIGH)
    assert np.std(cands[1:, :, 0]) > 0.001  # perturbed around it
    assert np.all(cands[:, :, 6] == cands[0, :, 6])  # gripper majority-voted, the same in every candidate


def test_openvla_scale_fill_and_clip() -> None:
    with FakePolicyServer(action=[0.5, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0]) as srv:
        b = backend("openvla", srv.url, action_scale_pos=2.0, segment_fill="still", perturb_sigma_m=0.0,
                    perturb_sigma_rad=0.0, perturb_sigma_gripper=0.0)
        nominal = sample(b, k=1)[0]
    assert nominal[0, 0] == pytest.approx(0.2)  # 1.0 m after scaling, clipped to the driver's bound
    assert nominal[0, 1] == pytest.approx(0.02)
    assert nominal[0, 6] == 1.0  # OpenVLA 0 = close -> ours 1 = closed
    assert np.all(nominal[1:, :6] == 0.0) and np.all(nominal[1:, 6] == 1.0)  # "still" after the first action
    assert b.health()["clipped_values"] == 1


def test_resamples_at_the_same_step_reuse_the_greedy_reply() -> None:
    with FakePolicyServer() as srv:
        b = backend("openvla", srv.url)
        a0, a1 = sample(b, seed=1), sample(b, seed=2)
        assert len(srv.requests) == 1
        np.testing.assert_array_equal(a0[0], a1[0])
        assert not np.array_equal(a0[1:], a1[1:])  # new seed, new perturbations
        sample(b, images={"overhead": IMAGE[::-1].copy()})  # a new frame is a new request
        assert len(srv.requests) == 2
        b.reset()
        sample(b, images={"overhead": IMAGE[::-1].copy()})
        assert len(srv.requests) == 3


@pytest.mark.parametrize("reply", [
    lambda a: {"action": a},
    jsonnumpy.dumps,  # the server's "encoded" mode: json-numpy inside a JSON string
    lambda a: a.reshape(1, 7),
    lambda a: a.tolist(),
])
def test_openvla_reply_variants_are_accepted(reply: Any) -> None:
    with FakePolicyServer(reply=lambda _p: reply(np.array([0.01, 0, 0, 0, 0, 0, 1.0]))) as srv:
        assert sample(backend("openvla", srv.url), k=1)[0, 0, 0] == pytest.approx(0.01)


def test_no_image_no_request() -> None:
    with FakePolicyServer() as srv:
        with pytest.raises(PolicyInputError, match="camera_rate_hz"):
            sample(backend("openvla", srv.url), images=None)
        with pytest.raises(PolicyInputError, match="uint8"):
            sample(backend("openvla", srv.url), images={"overhead": IMAGE.astype(np.float32)})
    assert srv.requests == []


# OpenVLA-OFT --------------------------------------------------------------------------------------
def test_oft_request_carries_both_images_proprio_and_instruction() -> None:
    with FakePolicyServer("oft") as srv:
        sample(backend("openvla_oft", srv.url))
    (req,) = srv.requests
    assert set(req) == {"full_image", "wrist_image", "state", "instruction"}
    assert req["full_image"].shape == (256, 256, 3) and req["wrist_image"].dtype == np.uint8
    np.testing.assert_array_equal(req["wrist_image"], req["full_image"])  # no wrist camera: the overhead twice
    assert req["state"].shape == (8,)  # LIBERO's layout: eef pos, axis-angle, 2 gripper values
    np.testing.assert_allclose(req["state"][:3], STATE[STATE_SPEC.block("ee_pos")], rtol=1e-6)
    np.testing.assert_allclose(req["state"][3:6], 0.0, atol=1e-9)  # identity orientation
    np.testing.assert_allclose(req["state"][6:], STATE[STATE_SPEC.block("gripper")], rtol=1e-6)


@pytest.mark.parametrize(("chunk_len", "horizon"), [(8, 4), (8, 8), (3, 8)])
def test_oft_chunk_is_truncated_or_held_to_h(chunk_len: int, horizon: int) -> None:
    with FakePolicyServer("oft", chunk_len=chunk_len) as srv:
        nominal = sample(backend("openvla_oft", srv.url), k=1, horizon=horizon)[0]
        chunk = srv.chunk()
    n = min(chunk_len, horizon)
    np.testing.assert_allclose(nominal[:n, 0], chunk[:n, 0], atol=1e-7)
    np.testing.assert_allclose(nominal[n:, 0], chunk[-1, 0], atol=1e-7)  # held: the last action repeated
    assert np.all(nominal[:, 6] == 0.0)


def test_oft_wrist_sources() -> None:
    with FakePolicyServer("oft") as srv:
        sample(backend("openvla_oft", srv.url, oft_wrist_source="none"))
        b = backend("openvla_oft", srv.url, oft_wrist_source="wrist")
        assert b.image_keys == ("overhead", "wrist")
        with pytest.raises(PolicyInputError, match="'wrist' camera"):
            sample(b)
        wrist = np.zeros((64, 64, 3), np.uint8)
        sample(b, images={"overhead": IMAGE, "wrist": wrist})
    assert "wrist_image" not in srv.requests[0]
    assert srv.requests[1]["wrist_image"].shape == (256, 256, 3) and srv.requests[1]["wrist_image"].max() == 0


def test_rotvec_from_rot6() -> None:
    def rz(t: float) -> np.ndarray:
        c, s = np.cos(t), np.sin(t)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])

    def rx(t: float) -> np.ndarray:
        c, s = np.cos(t), np.sin(t)
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])

    for m, want in [(np.eye(3), [0, 0, 0]), (rz(0.5), [0, 0, 0.5]), (rx(3.1), [3.1, 0, 0]), (rx(-1.0), [-1, 0, 0]),
                    (np.diag([1.0, -1.0, -1.0]), [np.pi, 0, 0])]:
        got = rotvec_from_rot6(np.concatenate([m[:, 0], m[:, 1]]))
        np.testing.assert_allclose(np.abs(got) if np.allclose(np.abs(want), [np.pi, 0, 0]) else got,
                                   want, atol=1e-9)
    with pytest.raises(PolicyConfigError, match="unknown proprio block 'nope'"):
        make_backend("openvla_oft", {"proprio_blocks": "ee_pos,nope"})
    assert proprio_vector(STATE, STATE_SPEC, ["task"]).shape == (5,)


# generic HTTP -------------------------------------------------------------------------------------
def test_generic_default_template_and_nested_response_path() -> None:
    chunk = np.tile([0.01, 0, 0, 0, 0, 0, 0.0], (5, 1))
    with FakePolicyServer("generic", encoding="json", reply=lambda p: {"result": {"chunk": chunk.tolist()}}) as srv:
        b = backend("http", srv.url, http_response_path="result.chunk", gripper_convention="closed_high",
                    http_path="/v1/infer")
        nominal = sample(b, k=1)[0]
    (req,) = srv.requests
    assert srv.paths == ["/v1/infer"]
    assert set(req) == {"instruction", "state", "image"}
    assert len(req["state"]) == STATE_SPEC.dim and np.array(req["image"]).shape == (256, 256, 3)
    np.testing.assert_allclose(nominal[:5], chunk, atol=1e-7)
    np.testing.assert_allclose(nominal[5:], chunk[-1:].repeat(3, 0), atol=1e-7)


def test_generic_template_placeholders_and_single_action() -> None:
    template = '{"obs": {"cam": "${image.wrist}", "s": "${state}"}, "task": "${instruction}", "n": "${horizon}", ' \
               '"keep": "literal ${state} stays"}'
    with FakePolicyServer("generic", reply=lambda p: {"a": np.array([0.0, 0.01, 0, 0, 0, 0, -1.0])}) as srv:
        b = backend("http", srv.url, http_request_template=template, http_response_path="a", http_returns="action",
                    http_encoding="json_numpy", gripper_convention="signed")
        assert b.image_keys == ("wrist",)
        nominal = sample(b, k=1, images={"wrist": IMAGE})[0]
    (req,) = srv.requests
    assert req["obs"]["cam"].shape == (256, 256, 3) and req["obs"]["s"].dtype == np.float32
    assert req["task"] == "open the drawer" and req["n"] == 8 and req["keep"] == "literal ${state} stays"
    assert nominal[0, 1] == pytest.approx(0.01) and np.all(nominal[:, 6] == 0.0)  # signed -1 = open


def test_generic_server_that_samples_k_candidates_itself() -> None:
    def reply(p: dict) -> dict:
        rng = np.random.default_rng(p["seed"])
        return {"candidates": (rng.normal(0, 0.01, (p["k"] + 2, p["horizon"], 7))).tolist()}
    template = '{"instruction": "${instruction}", "k": "${k}", "horizon": "${horizon}", "seed": "${seed}", ' \
               '"temperature": "${temperature}"}'
    with FakePolicyServer("generic", encoding="json", reply=reply) as srv:
        b = backend("http", srv.url, http_request_template=template, http_response_path="candidates",
                    http_returns="candidates", gripper_convention="closed_high")
        assert b.image_keys == ()
        c1, c2 = sample(b, k=5, images=None, seed=1), sample(b, k=5, images=None, seed=2)
    assert c1.shape == (5, 8, 7) and not np.array_equal(c1, c2)
    assert srv.requests[0]["k"] == 5 and srv.requests[0]["seed"] != srv.requests[1]["seed"]
    assert np.all(c1[:, :, 6] >= 0.0)  # clipped into [0, 1]


@pytest.mark.parametrize(("kw", "needle"), [
    ({"http_request_template": '{"x": "${nope}"}'}, r"unknown placeholder \$\{nope\}"),
    ({"http_request_template": '{"x": '}, "not JSON"),
    ({"http_returns": "everything"}, "http_returns"),
    ({"policy_url": "file:///etc/passwd"}, "URL"),
    ({"gripper_convention": "inverted"}, "gripper_convention"),
])
def test_generic_bad_configuration_fails_at_construction(kw: dict, needle: str) -> None:
    with pytest.raises(PolicyConfigError, match=needle):
        make_backend("http", kw)


def test_generic_missing_response_path_names_it_and_the_server_error() -> None:
    with (FakePolicyServer("generic", encoding="json", reply=lambda p: {"error": "model not loaded"}) as srv,
          pytest.raises(PolicyServerError, match=r"no 'result.chunk'.*model not loaded") as info):
        sample(backend("http", srv.url, http_response_path="result.chunk"))
    assert info.value.kind == "error_reply"


# a bad reply never becomes an action -------------------------------------------------------------
CASES = [("openvla", "openvla", {}), ("openvla_oft", "oft", {}),
         ("http", "generic", {"http_response_path": "", "http_encoding": "json_numpy"})]


@pytest.mark.parametrize(("name", "protocol", "kw"), CASES, ids=[c[0] for c in CASES])
@pytest.mark.parametrize(("mode", "kind"), [
    ("error", "error_reply"), ("wrong_shape", "shape"), ("nan", "nan"), ("malformed", "malformed_json"),
    ("http500", "http_status"), ("sleep", "timeout"), ("refused", "refused"), ("object_dtype", "bad_array"),
])
def test_a_bad_reply_raises_and_yields_no_candidates(name: str, protocol: str, kw: dict, mode: str,
                                                     kind: str) -> None:
    reply = (lambda p: [np.array([0.01, 0, 0, 0, 0, 0, 1.0])] * 3) if protocol == "generic" else None
    with FakePolicyServer(protocol, mode="good" if mode == "refused" else mode, delay_s=1.5, reply=reply) as srv:
        url = f"http://127.0.0.1:{free_port()}" if mode == "refused" else srv.url
        b = backend(name, url, **({"policy_timeout_s": 0.3} if mode == "sleep" else {}), **kw)
        out: list[np.ndarray] = []
        with pytest.raises(PolicyServerError) as info:
            out.append(sample(b))
        assert out == []
        assert info.value.kind == kind and url in str(info.value)
        # and the same backend works once the server answers well again (nothing stuck, nothing cached)
        if mode != "refused":
            srv.mode = "good"
            assert np.all(np.isfinite(sample(b)))


# counterparts of the real deploy scripts' failure modes --------------------------------------------
def test_openvla_without_unnorm_key_on_a_multi_dataset_model_says_to_set_it() -> None:
    # openvla/openvla-7b: many datasets, so prismatic asserts without an unnorm_key and deploy.py answers "error"
    with FakePolicyServer("openvla", norm_stats=("bridge_orig", "fractal20220817_data")) as srv:
        with pytest.raises(PolicyServerError) as err:
            sample(backend("openvla", srv.url))
        assert "more than one dataset" in srv.log[-1]
        msg = str(err.value)
        assert "no unnorm_key was sent" in msg and "policy_sampler's unnorm_key" in msg and "bridge_orig" in msg
        assert srv.url in msg
        # with a key the checkpoint knows, the same server answers
        assert sample(backend("openvla", srv.url, unnorm_key="bridge_orig")).shape == (16, 8, 7)
        with pytest.raises(PolicyServerError, match="check that unnorm_key 'libero' is one of"):
            sample(backend("openvla", srv.url, unnorm_key="libero"))


def test_openvla_error_that_names_the_keys_is_passed_on() -> None:
    said = {"error": "please pass a `unnorm_key` from the following options: dict_keys(['bridge_orig', 'kuka'])"}
    with FakePolicyServer("openvla", reply=lambda _p: said) as srv, \
            pytest.raises(PolicyServerError, match="the server offers: bridge_orig, kuka"):
        sample(backend("openvla", srv.url))


def test_oft_sends_the_two_images_the_documented_server_command_expects() -> None:
    # docs/robot.md's command starts OFT's deploy.py with --num_images_in_input 2 (full + wrist)
    with FakePolicyServer("oft", num_images=2) as srv:
        assert sample(backend("openvla_oft", srv.url)).shape[0] == 16
    assert "--num_images_in_input 2" in (Path(__file__).resolve().parents[2] / "docs/robot.md").read_text()
    # the script's own default (3) refuses our two images, and the error says so by URL
    with FakePolicyServer("oft", num_images=3) as srv, pytest.raises(PolicyServerError, match="error"):
        sample(backend("openvla_oft", srv.url))
