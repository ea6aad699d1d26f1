"""The onnxruntime DMCA policy driving the in-process engine, its link rules and its two-stage API."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dmca.agent.features import build_features
from dmca.agent.links import LinkRule, parse_link_rule, select_links
from dmca.agent.observation import Observation
from dmca.agent.onnx_policy import MODELS_DIR, OnnxDmcaPolicy, resolve_card
from dmca.agent.policy import IntentLookup, Policy, PolicyOutput
from dmca.errors import UserError
from dmca.sim_world.engine import BatchedEngine, run_episodes
from dmca.sim_world.scenario import Scenario

STEPS = 20


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    """An untrained model (seed 0) exported to a temporary folder."""
    torch = pytest.importorskip("torch")
    from dmca.training.export import export_onnx
    from dmca.training.model import DMCANet, NetConfig

    torch.set_num_threads(1)
    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("models")
    export_onnx(DMCANet(NetConfig()), out, "u", {"seed": 0})
    return out


def _circle(n: int = 6, R: float = 3.0, r: float = 0.3, steps: int = STEPS) -> Scenario:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    starts = np.stack([R * np.cos(a), R * np.sin(a)], axis=1)
    return Scenario.make("circle", starts, -starts, r, max_steps=steps)


def _crowd(steps: int = STEPS) -> Scenario:
    """A denser random scene with obstacles so agents have obstacles, candidates and non-candidates."""
    rng = np.random.default_rng(4)
    starts = np.array([[x, y] for x in np.linspace(-6, 6, 4) for y in np.linspace(-4.5, 4.5, 3)])
    goals = -starts + rng.uniform(-0.3, 0.3, starts.shape)
    return Scenario.make("crowd", starts, goals, 0.3, obstacle_centers=[[0.0, 0.0], [3.0, 1.5]],
                         obstacle_radii=0.5, max_steps=steps)


class Recorder(Policy):
    """Delegates to a policy and keeps every (observation, output)."""

    def __init__(self, inner: OnnxDmcaPolicy):
        self.inner = inner
        self.communicates = inner.communicates
        self.seen: list[tuple[Observation, PolicyOutput]] = []

    def reset(self, seed: int) -> None:
        self.inner.reset(seed)

    def act(self, obs: Observation, lookup: IntentLookup | None = None) -> PolicyOutput:
        out = self.inner.act(obs, lookup)
        self.seen.append((obs, out))
        return out


def _run(policy: Policy, scen: list[Scenario], seed: int = 0):
    return run_episodes(scen, policy, seed=seed)


def test_comm_goal_model_reads_the_same_communicated_state_as_training(tmp_path):
    """A model with the neighbour's goal in its communicated state (DESIGN §3 experiment): the runtime policy
    feeds the same 12 values the training code builds, from real engine replies."""
    torch = pytest.importorskip("torch")
    from dmca.agent.features import comm_states
    from dmca.training.export import export_onnx
    from dmca.training.model import DMCANet, NetConfig

    torch.manual_seed(1)
    net = DMCANet(NetConfig(nav_layers=(32,), lstm_hidden=8, comm_goal=True)).eval()
    export_onnx(net, tmp_path, "g", {})
    pol = OnnxDmcaPolicy(tmp_path / "g.json", link_rule="broadcast")
    assert pol.spec.comm_goal
    engine = BatchedEngine([_crowd()])
    obs = engine.observation
    feat = pol.features(obs)
    asked = pol.select_links(feat)
    replies = engine.lookup(feat.cand_ids, asked)
    pol.decide(obs, feat, replies, asked)
    comm, made = comm_states(obs, feat, replies, asked, comm_goal=True)
    assert comm.shape[-1] == 12 and made.any()
    with torch.no_grad():
        ref, _ = net(*(torch.as_tensor(a, dtype=torch.float32) for a in
                       (feat.ego, feat.obs, feat.obs_mask, comm, made)))
    np.testing.assert_allclose(pol.last_logits, ref.numpy(), atol=1e-4)
    # Fed the paper's 10 values instead, the graph refuses: the spec travels with the model.
    arrays = {"ego": feat.ego, "obs": feat.obs, "obs_mask": feat.obs_mask, "comm": comm[..., :10],
              "comm_mask": made}
    feed = {n: np.ascontiguousarray(arrays[n], dtype=t) for n, t in pol._policy_in}
    with pytest.raises(Exception, match="comm"):
        pol._policy.run(None, feed)


@pytest.mark.parametrize("rule", ["learned", "none", "broadcast", "distance:3.5"])
def test_drives_engine_links_only_to_candidates(model_dir, rule):
    pol = Recorder(OnnxDmcaPolicy(model_dir / "u.json", link_rule=rule))
    recs = _run(pol, [_circle(), _crowd()])
    assert [r.steps for r in recs] == [STEPS, STEPS]
    for r in recs:
        assert np.isfinite(r.positions).all() and r.positions.shape == (STEPS + 1, r.n_agents, 2)
        assert r.links is not None and r.links.shape[:2] == (STEPS, r.n_agents)
        # a recorded link is another agent of the episode within r_neighbor (6 m) at that step
        t, i, c = np.nonzero(r.links >= 0)
        j = r.links[t, i, c]
        assert (j != i).all() and (j < r.n_agents).all()
        d = np.hypot(*(r.positions[t, i] - r.positions[t, j]).T)
        assert (d <= 6.0 + 1e-9).all()
    spec = pol.inner.spec
    total_asked = total_cand = 0
    for obs, out in pol.seen:
        feat = build_features(obs, spec)
        assert out.asked is not None and out.links is not None and out.link_ids is not None
        assert not (out.asked & ~feat.cand_mask).any()  # only candidates are asked
        assert not (out.links & ~out.asked).any()  # a link needs a query
        assert np.array_equal(out.link_ids, feat.cand_ids)
        assert (out.link_ids[out.links] >= 0).all()
        assert np.array_equal(out.links, out.asked)  # in-process every query is answered
        total_asked += int(out.asked.sum())
        total_cand += int(feat.cand_mask.sum())
        if rule == "none":
            assert not out.asked.any()
        elif rule == "broadcast":
            assert np.array_equal(out.asked, feat.cand_mask)
        elif rule.startswith("distance:"):
            near = np.hypot(feat.cand[..., 0], feat.cand[..., 1]) <= 3.5
            assert np.array_equal(out.asked, feat.cand_mask & near)
    assert total_cand > 0
    n_links = sum(int(r.n_links.sum()) for r in recs)
    if rule == "none":
        assert n_links == 0 and sum(int(r.n_asked.sum()) for r in recs) == 0
    if rule == "broadcast":
        assert n_links == total_asked == total_cand
    if rule.startswith("distance:"):
        assert 0 < total_asked < total_cand


def test_learned_rule_is_p_link_threshold(model_dir):
    pol = OnnxDmcaPolicy(model_dir / "u.json")
    eng = BatchedEngine([_crowd()])
    feat = pol.features(eng.observation)
    asked = pol.select_links(feat)
    assert pol.last_p_link is not None and pol.last_p_link.shape == feat.cand_mask.shape
    assert np.array_equal(asked, feat.cand_mask & (pol.last_p_link > 0.5))
    # lower the bar through a fake p_link: select_links with the rule alone
    ones = np.ones_like(pol.last_p_link)
    assert np.array_equal(select_links(LinkRule("learned"), feat, ones), feat.cand_mask)


def test_non_learned_rules_do_not_run_the_links_graph(model_dir):
    pol = OnnxDmcaPolicy(model_dir / "u.json", link_rule="broadcast")

    class Boom:
        def run(self, *a, **k):
            raise AssertionError("links graph ran")

    pol._links = Boom()  # type: ignore[assignment]
    _run(pol, [_circle(steps=3)])
    assert pol.last_p_link is None


def test_deterministic(model_dir):
    a = _run(OnnxDmcaPolicy(model_dir / "u.json", link_rule="broadcast"), [_circle(), _crowd()])
    b = _run(OnnxDmcaPolicy(model_dir / "u.json", link_rule="broadcast"), [_circle(), _crowd()])
    for x, y in zip(a, b):
        assert np.array_equal(x.positions, y.positions) and np.array_equal(x.links, y.links)
    # stochastic: same seed, same run; the seed comes from run_episodes (reset)
    pol = OnnxDmcaPolicy(model_dir / "u.json", stochastic=True)
    s1 = _run(pol, [_crowd()], seed=1)[0]
    s1b = _run(pol, [_crowd()], seed=1)[0]
    s2 = _run(pol, [_crowd()], seed=2)[0]
    assert np.array_equal(s1.positions, s1b.positions)
    assert not np.array_equal(s1.positions, s2.positions)


def test_two_stage_api_equals_act(model_dir):
    pol = OnnxDmcaPolicy(model_dir / "u.json", link_rule="broadcast")
    eng = BatchedEngine([_crowd()])
    obs = eng.observation
    ref = pol.act(obs, eng.lookup)
    feat = pol.features(obs)
    asked = pol.select_links(feat)
    replies = eng.lookup(feat.cand_ids, asked)
    # a peer that fails to answer is no link
    replies_fail = replace(replies, ok=replies.ok & (np.arange(asked.shape[0]) % 2 == 0)[:, None])
    out = pol.decide(obs, feat, replies, asked)
    for k in ("speed", "dpsi", "action", "links", "link_ids", "asked"):
        assert np.array_equal(getattr(out, k), getattr(ref, k)), k
    out_f = pol.decide(obs, feat, replies_fail, asked)
    assert np.array_equal(out_f.asked, asked) and np.array_equal(out_f.links, asked & replies_fail.ok)
    # batching: one row alone decides the same as inside the batch
    pol.act(obs, eng.lookup)
    batch_logits = pol.last_logits.copy()
    row = pol.act(obs.take(np.array([3])), eng.lookup)
    assert row.action[0] == ref.action[3]
    np.testing.assert_allclose(pol.last_logits[0], batch_logits[3], atol=1e-5)


def test_no_lookup_means_no_queries(model_dir):
    pol = OnnxDmcaPolicy(model_dir / "u.json", link_rule="broadcast")
    out = pol.act(BatchedEngine([_crowd()]).observation, None)
    assert not out.asked.any() and not out.links.any()


def test_empty_batch(model_dir):
    pol = OnnxDmcaPolicy(model_dir / "u.json")
    obs = BatchedEngine([_circle()]).observation.take(np.array([], dtype=np.int64))
    out = pol.act(obs, None)
    assert out.speed.shape == (0,) and out.links.shape == (0, 3)


def test_model_resolution_and_errors(model_dir, tmp_path):
    assert resolve_card(model_dir / "u.links.onnx") == model_dir / "u.json"
    assert resolve_card(model_dir / "u.policy.onnx") == model_dir / "u.json"
    assert resolve_card("u", models_dir=model_dir) == model_dir / "u.json"
    assert resolve_card(model_dir) == model_dir / "u.json"
    with pytest.raises(UserError, match="not found"):
        OnnxDmcaPolicy("no-such-model", models_dir=model_dir)
    for f in model_dir.iterdir():
        shutil.copy(f, tmp_path / f.name)
    with (tmp_path / "u.policy.onnx").open("r+b") as fh:
        fh.seek(-1, 2)
        last = fh.read(1)
        fh.seek(-1, 2)
        fh.write(bytes([last[0] ^ 1]))
    with pytest.raises(UserError, match="sha256"):
        OnnxDmcaPolicy(tmp_path / "u.json")
    card = json.loads((model_dir / "u.json").read_text())
    card["feature_spec_version"] = 999
    (tmp_path / "u.json").write_text(json.dumps(card))
    with pytest.raises(UserError, match="feature spec version"):
        OnnxDmcaPolicy(tmp_path / "u.json", verify_sha256=False)


def test_parse_link_rule():
    assert parse_link_rule("learned") == LinkRule("learned")
    assert parse_link_rule(" Broadcast ") == LinkRule("broadcast")
    assert parse_link_rule("distance:6") == LinkRule("distance", 6.0)
    assert str(parse_link_rule("distance:2.5")) == "distance:2.5"
    for bad in ("distance:", "distance:-1", "distance:abc", "distance:inf", "sometimes", ""):
        with pytest.raises(ValueError, match="link rule"):
            parse_link_rule(bad)
    with pytest.raises(ValueError, match="link rule"):
        OnnxDmcaPolicy("whatever", link_rule="maybe")


def test_runtime_does_not_import_torch():
    code = ("import sys, dmca.agent.onnx_policy, dmca.agent.links; "
            "sys.exit(1 if 'torch' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0


def test_shipped_untrained_model_loads():
    if not (MODELS_DIR / "untrained.json").is_file():
        pytest.skip("models/untrained.* not exported")
    pol = OnnxDmcaPolicy("untrained")
    recs = _run(pol, [_circle(steps=5)])
    assert recs[0].steps == 5
