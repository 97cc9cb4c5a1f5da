"""Built-in mixture policy: instruction/guidance conditioning, temperature, horizons, bounds."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from physreflect_ros.core.normalization import NormStats
from physreflect_ros.core.toy import REDUCE, ToyConfig, make_toy_dataset
from physreflect_ros.policies.base import PolicyBackend
from physreflect_ros.policies.builtin import BuiltinPolicy, PolicyConfig
from physreflect_ros.policies.errors import PolicyConfigError, PolicyError, PolicyInputError
from physreflect_ros.policies.text import HashedTextEncoder, feature_ids, tokenize

H = 4


@pytest.fixture(scope="module")
def trained_policy() -> tuple[BuiltinPolicy, np.ndarray]:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    ds = make_toy_dataset(150, ToyConfig(n_extra=0), np.random.default_rng(0), reduce_fraction=0.4)
    stats = NormStats.fit(ds.states, ds.actions, ds.next_states)
    pol = BuiltinPolicy(PolicyConfig(ds.state_dim, horizon=H, n_components=3, hidden=(64, 64), text_dim=16), stats)
    opt = torch.optim.Adam(pol.parameters(), lr=3e-3)
    starts = ds.segment_starts(H)
    rng = np.random.default_rng(1)
    first = last = 0.0
    for step in range(300):
        s0, seg, iid = ds.segments(H, starts[rng.integers(0, starts.size, 128)])
        loss = pol.nll(torch.from_numpy(s0), ds.instruction_strings(iid), torch.from_numpy(seg)).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = float(loss.detach()) if step == 0 else first
        last = float(loss.detach())
    assert last < first
    return pol, ds.states[0]


def test_protocol_and_shapes(trained_policy) -> None:
    pol, s = trained_policy
    assert isinstance(pol, PolicyBackend)
    out = pol.sample(s, "move left", k=5, horizon=H, rng=np.random.default_rng(0))
    assert out.shape == (5, H, 7) and out.dtype == np.float32
    assert pol.default_horizon == H and pol.action_dim == 7 and pol.default_k == 16
    pol.reset()


def test_instruction_changes_distribution(trained_policy) -> None:
    pol, s = trained_policy
    rng = np.random.default_rng(0)
    left = pol.sample(s, "move left", k=200, horizon=H, rng=rng)
    right = pol.sample(s, "move right", k=200, horizon=H, rng=rng)
    assert left[:, :, 1].mean() < -0.15 and right[:, :, 1].mean() > 0.15


def test_guidance_token_changes_distribution(trained_policy) -> None:
    pol, s = trained_policy
    rng = np.random.default_rng(0)
    plain = pol.sample(s, "move right", k=200, horizon=H, rng=rng)
    guided = pol.sample(s, f"move right {REDUCE}", k=200, horizon=H, rng=rng)
    assert abs(guided[:, :, 1].mean()) < 0.6 * abs(plain[:, :, 1].mean())


def test_temperature(trained_policy) -> None:
    pol, s = trained_policy
    greedy = pol.sample(s, "lift up", k=4, horizon=H, temperature=0.0, rng=np.random.default_rng(0))
    np.testing.assert_allclose(greedy, np.repeat(greedy[:1], 4, 0))
    cold = pol.sample(s, "lift up", k=300, horizon=H, temperature=0.2, rng=np.random.default_rng(1))
    hot = pol.sample(s, "lift up", k=300, horizon=H, temperature=2.0, rng=np.random.default_rng(1))
    assert cold[:, :, :6].std(0).mean() < hot[:, :, :6].std(0).mean()
    a = pol.sample(s, "lift up", k=3, horizon=H, rng=np.random.default_rng(7))
    b = pol.sample(s, "lift up", k=3, horizon=H, rng=np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)


def test_horizon_truncate_repeat_requery(trained_policy) -> None:
    pol, s = trained_policy
    full = pol.sample(s, "move left", k=3, horizon=H, rng=np.random.default_rng(0))
    short = pol.sample(s, "move left", k=3, horizon=2, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(short, full[:, :2])
    long = pol.sample(s, "move left", k=3, horizon=H + 3, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(long[:, :H], full)
    np.testing.assert_array_equal(long[:, H:], np.repeat(full[:, -1:], 3, 1))
    with pytest.raises(PolicyInputError, match="dynamics"):
        pol.sample(s, "move left", k=3, horizon=H + 1, extend="requery")
    calls: list[tuple[int, ...]] = []

    def dyn(states: np.ndarray, segs: np.ndarray) -> np.ndarray:
        calls.append(segs.shape)
        return states + 0.01

    pol.dynamics = dyn
    try:
        rq = pol.sample(s, "move left", k=3, horizon=2 * H + 1, extend="requery", rng=np.random.default_rng(0))
    finally:
        pol.dynamics = None
    assert rq.shape == (3, 2 * H + 1, 7) and calls == [(3, H, 7), (3, H, 7)]


def test_bounds_clip_and_input_errors() -> None:
    cfg = PolicyConfig(
        3,
        horizon=2,
        hidden=(8,),
        text_dim=4,
        n_buckets=64,
        action_low=(-0.1,) * 6 + (0.0,),
        action_high=(0.1,) * 6 + (1.0,),
    )
    stats = NormStats(np.zeros(3), np.ones(3), np.zeros(7), np.full(7, 10.0), np.zeros(3), np.ones(3))
    pol = BuiltinPolicy(cfg, stats)
    out = pol.sample(np.zeros(3), "x", k=50, horizon=2, temperature=3.0, rng=np.random.default_rng(0))
    assert out[:, :, :6].max() <= 0.1 and out[:, :, :6].min() >= -0.1
    assert out[:, :, 6].min() >= 0.0 and out[:, :, 6].max() <= 1.0
    with pytest.raises(PolicyInputError, match="state must have shape"):
        pol.sample(np.zeros(4), "x", k=1, horizon=2)
    with pytest.raises(PolicyInputError, match="k"):
        pol.sample(np.zeros(3), "x", k=0, horizon=2)
    with pytest.raises(PolicyInputError, match="temperature"):
        pol.sample(np.zeros(3), "x", k=1, horizon=2, temperature=-1)
    with pytest.raises(PolicyConfigError, match="action bounds"):
        PolicyConfig(3, action_low=(0.0,))
    assert issubclass(PolicyConfigError, PolicyError)


def test_tokenizer_and_encoder() -> None:
    assert tokenize("Move LEFT [reduce_force]") == (["move", "left"], ["[reduce_force]"])
    t1, g1 = feature_ids("move left [reduce_force]", 4096)
    t2, g2 = feature_ids("move left", 4096)
    assert t1 == t2 and len(g1) == 1 and g2 == []
    assert feature_ids("move left", 4096) == (t2, g2)  # stable across calls (CRC32, not hash())
    enc = HashedTextEncoder(8, 512)
    e = enc(["move left", "move left [reduce_force]", ""])
    assert e.shape == (3, 16)
    torch.testing.assert_close(e[0, :8], e[1, :8])
    assert torch.all(e[0, 8:] == 0) and not torch.all(e[1, 8:] == 0)


def test_ignored_inputs_hide_state_dims() -> None:
    torch.manual_seed(0)
    cfg = PolicyConfig(5, horizon=H, n_components=2, hidden=(16,), text_dim=8, ignored_inputs=(1, 3))
    pol = BuiltinPolicy(cfg)
    s = torch.zeros(2, 5)
    s[1, 1] = 5.0
    s[1, 3] = -2.0
    lp, mu, _sd = pol.distribution(s, ["go", "go"])
    torch.testing.assert_close(mu[0], mu[1])
    torch.testing.assert_close(lp[0], lp[1])
    s[1, 0] = 1.0
    assert not torch.allclose(pol.distribution(s, ["go", "go"])[1][0], pol.distribution(s, ["go", "go"])[1][1])
    assert PolicyConfig.from_dict(cfg.to_dict()).ignored_inputs == (1, 3)
    assert "in_mask" not in pol.state_dict()  # rebuilt from the config, older checkpoints still load
    with pytest.raises(PolicyConfigError):
        PolicyConfig(5, ignored_inputs=(5,))


def test_fine_inputs_resolve_small_relative_errors() -> None:
    torch.manual_seed(0)
    cfg = PolicyConfig(4, horizon=H, n_components=2, hidden=(16,), text_dim=8, fine_inputs=(2,), fine_scale=0.02)
    pol = BuiltinPolicy(cfg)
    assert pol.trunk.net[0].in_features == 4 + 1 + pol.encoder.out_dim  # one extra squashed copy
    s = torch.zeros(2, 4)
    s[1, 2] = 0.01  # 1 cm: tanh(0.5) = 0.46 in the fine copy
    x_mu = pol.distribution(s, ["go", "go"])[1]
    assert not torch.allclose(x_mu[0], x_mu[1])
    assert PolicyConfig.from_dict(cfg.to_dict()).fine_inputs == (2,)
    assert PolicyConfig.from_dict({k: v for k, v in cfg.to_dict().items() if k != "fine_inputs"}).fine_inputs == ()
    with pytest.raises(PolicyConfigError):
        PolicyConfig(4, fine_inputs=(4,))
    with pytest.raises(PolicyConfigError):
        PolicyConfig(4, fine_inputs=(1,), fine_scale=0.0)


def _release_data(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """States (n,2) and segments (n,H,7): close while s[0] > 0, open from the step where it is <= 0.

    Like a release: the gripper decision flips at one point of the state while the motion stays the
    same, so only a head that resolves the gripper on its own gets the moment right.
    """
    s = np.stack([rng.uniform(-1, 1, n), rng.normal(size=n)], axis=1).astype(np.float32)
    seg = np.zeros((n, H, 7), dtype=np.float32)
    seg[:, :, :6] = rng.normal(0.0, 0.05, size=(n, H, 6))
    # step h of the segment sees the state moved by -0.1 * h: the label opens once that is <= 0
    x_h = s[:, :1] - 0.1 * np.arange(H)[None]
    seg[:, :, 6] = (x_h > 0).astype(np.float32)
    return s, seg


def _fit(cfg: PolicyConfig, steps: int = 400) -> BuiltinPolicy:
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    s, seg = _release_data(4000, rng)
    stats = NormStats.fit(s, seg[:, 0], s)  # one transition per sample: state, first action, (unused) next state
    pol = BuiltinPolicy(cfg, stats)
    opt = torch.optim.Adam(pol.parameters(), lr=3e-3)
    for _ in range(steps):
        rows = rng.integers(0, len(s), 256)
        loss = pol.nll(torch.from_numpy(s[rows]), ["release"] * 256, torch.from_numpy(seg[rows])).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return pol


def test_bernoulli_gripper_is_an_exact_open_or_closed_command_learned_per_state() -> None:
    torch.set_num_threads(1)
    cfg = PolicyConfig(2, horizon=H, n_components=2, hidden=(64, 64), text_dim=8, gripper_head="bernoulli")
    assert cfg.bernoulli_gripper
    pol = _fit(cfg)
    rng = np.random.default_rng(1)
    closed_side = pol.sample(np.array([0.5, 0.0]), "release", k=400, horizon=H, rng=rng)
    open_side = pol.sample(np.array([-0.5, 0.0]), "release", k=400, horizon=H, rng=rng)
    g = np.concatenate([closed_side[:, :, 6], open_side[:, :, 6]])
    assert set(np.unique(g)) <= {0.0, 1.0}  # never a half-closed squeeze
    assert closed_side[:, 0, 6].mean() > 0.95 and open_side[:, 0, 6].mean() < 0.05
    # the step where the label flips inside the segment: state 0.15 -> closed at h = 0, 1, open from h = 2
    mid = pol.sample(np.array([0.15, 0.0]), "release", k=400, horizon=H, rng=rng)[:, :, 6].mean(0)
    assert mid[0] > 0.9 and mid[1] > 0.8 and mid[2] < 0.2 and mid[3] < 0.1
    # T = 0 thresholds the most likely component's probability at 0.5
    greedy = pol.sample(np.array([-0.5, 0.0]), "release", k=3, horizon=H, temperature=0.0)
    assert np.all(greedy[:, :, 6] == 0.0)
    # reparameterized samples (stage c): exact 0/1 values that carry a gradient to the gripper logits
    raw, log_pi = pol.rsample_components(torch.tensor([[0.15, 0.0]]), ["release"], 3)
    assert raw.shape == (1, 2, 3, H, 7) and log_pi.shape == (1, 2)
    assert set(torch.unique(raw[..., 6].detach()).tolist()) <= {0.0, 1.0}
    raw[..., 6].sum().backward()
    assert pol.head.weight.grad is not None and pol.head.weight.grad.abs().sum() > 0


def test_gaussian_gripper_head_and_older_configs() -> None:
    assert PolicyConfig(2).gripper_head == "gaussian"  # the default, as the committed checkpoints
    old = PolicyConfig(2, horizon=H, n_components=2, hidden=(16,), text_dim=8, gripper_head="bernoulli").to_dict()
    del old["gripper_head"]  # saved before the field existed: those policies were trained Gaussian
    cfg = PolicyConfig.from_dict(old)
    assert cfg.gripper_head == "gaussian" and not cfg.bernoulli_gripper
    pol = BuiltinPolicy(cfg)
    assert pol.head.out_features == 2 * (1 + 2 * H * 7)
    bern = PolicyConfig(2, horizon=H, n_components=2, hidden=(16,), text_dim=8, gripper_head="bernoulli")
    assert BuiltinPolicy(bern).head.out_features == 2 * (1 + 2 * H * 6 + H)
    out = pol.sample(np.zeros(2), "x", k=50, horizon=H, rng=np.random.default_rng(0))
    assert out.shape == (50, H, 7) and out[:, :, 6].min() >= 0.0 and out[:, :, 6].max() <= 1.0
    with pytest.raises(PolicyConfigError, match="gripper_head"):
        PolicyConfig(2, gripper_head="beta")
    with pytest.raises(PolicyConfigError, match="gripper in \\[0, 1\\]"):
        PolicyConfig(2, action_low=(-1.0,) * 7, gripper_head="bernoulli")
    assert PolicyConfig(2, action_low=(-1.0,) * 7).action_low[6] == -1.0
