"""The PyTorch model, its ONNX export (torch vs onnxruntime parity) and the model card."""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")

from dmca.agent.features import FEATURE_SPEC_VERSION, FeatureSpec  # noqa: E402
from dmca.errors import UserError  # noqa: E402
from dmca.training import export_cli  # noqa: E402
from dmca.training.export import POLICY_INPUTS, export_onnx, random_inputs  # noqa: E402
from dmca.training.model import (  # noqa: E402
    DMCANet,
    NetConfig,
    gumbel_links,
    link_log_prob,
    load_checkpoint,
    save_checkpoint,
    widen_for_comm_goal,
)

TOL = 1e-4


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _session(path: Path) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.set_num_threads(1)
    torch.manual_seed(3)
    net = DMCANet(NetConfig()).eval()
    out = tmp_path_factory.mktemp("export")
    res = export_onnx(net, out, "t", {"seed": 7, "recipe": {"lr": 1e-4}, "wall_time_s": 12.5, "note": "x"})
    return net, res


@pytest.fixture(scope="module")
def exported_lstm(tmp_path_factory):
    """The GA3C-style baseline (LSTM encoder, no communication), through the CLI."""
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("export_lstm")
    parser = argparse.ArgumentParser()
    export_cli.add_arguments(parser)
    args = parser.parse_args(["--untrained", "--seed", "5", "--out", str(out), "--name", "ga3c",
                              "--encoder", "lstm", "--no-communicate"])
    assert export_cli.run(args) == 0
    torch.manual_seed(5)
    net = DMCANet(NetConfig(encoder="lstm", communicate=False)).eval()
    return net, out


def _parity(net: DMCANet, links: Path, policy: Path, batch: int, mask: str, seed: int) -> dict[str, float]:
    cfg = net.config
    x = random_inputs(batch, cfg.k_obs, cfg.k_comm, np.random.default_rng(seed), mask, cfg.comm_goal)
    t = {k: torch.from_numpy(v) for k, v in x.items()}
    with torch.no_grad():
        p_ref = net.p_link(t["cand"]).numpy()
        lg_ref, v_ref = (y.numpy() for y in net(*(t[k] for k in POLICY_INPUTS)))
    (p,) = _session(links).run(None, {"cand": x["cand"]})
    lg, v = _session(policy).run(None, {k: x[k] for k in POLICY_INPUTS})
    assert p.shape == (batch, cfg.k_comm) and lg.shape == (batch, 11) and v.shape == (batch,)
    # The learned rule's decisions agree wherever p_link is not within float noise of the threshold.
    clear = np.abs(p_ref - 0.5) > 1e-5
    assert np.array_equal((p > 0.5)[clear], (p_ref > 0.5)[clear])
    return {
        "p_link": float(np.abs(p - p_ref).max()),
        "logits": float(np.abs(lg - lg_ref).max()),
        "value": float(np.abs(v - v_ref).max()),
    }


@pytest.mark.parametrize("batch", [1, 37])
@pytest.mark.parametrize("mask", ["empty", "full", "random"])
def test_onnx_matches_torch(exported, batch, mask):
    net, res = exported
    d = _parity(net, res.links, res.policy, batch, mask, seed=batch)
    assert max(d.values()) < TOL, d


@pytest.mark.parametrize("batch", [1, 37])
def test_lstm_baseline_onnx_matches_torch(exported_lstm, batch):
    net, out = exported_lstm
    for mask in ("empty", "full", "random"):
        d = _parity(net, out / "ga3c.links.onnx", out / "ga3c.policy.onnx", batch, mask, seed=batch)
        assert max(d.values()) < TOL, d
    card = json.loads((out / "ga3c.json").read_text())
    assert card["net_config"]["encoder"] == "lstm" and card["net_config"]["communicate"] is False
    assert card["training"]["seed"] == 5


def test_model_card(exported):
    net, res = exported
    card = json.loads(res.card.read_text())
    assert (res.card.name, res.links.name, res.policy.name) == ("t.json", "t.links.onnx", "t.policy.onnx")
    assert card["feature_spec_version"] == FEATURE_SPEC_VERSION
    assert card["feature_spec"] == FeatureSpec().to_dict()
    assert (card["k_obs"], card["k_comm"]) == (10, 3)
    assert NetConfig.from_dict(card["net_config"]) == net.config
    assert card["training"] == {"recipe": {"lr": 1e-4}, "seed": 7, "wall_time_s": 12.5}
    assert "evaluation" in card and card["evaluation"] is None
    assert card["note"] == "x"
    assert card["opset"] == 18
    assert max(card["parity_max_abs_diff"].values()) < TOL
    for key, path in (("links", res.links), ("policy", res.policy)):
        g = card["graphs"][key]
        assert g["file"] == path.name
        assert g["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
        assert g["exporter"] in ("dynamo", "legacy")
    # Weights inline: no external data files, and the policy graph carries its 1.3 M weights itself.
    assert not list(res.card.parent.glob("*.data"))
    assert res.policy.stat().st_size > 4 * net.config.nav_layers[0] * 256
    sess = _session(res.policy)
    assert [i.name for i in sess.get_inputs()] == POLICY_INPUTS
    assert [o.name for o in sess.get_outputs()] == ["logits", "value"]
    import onnx

    model = onnx.load(str(res.policy), load_external_data=False)
    assert any(o.version == 18 for o in model.opset_import if o.domain in ("", "ai.onnx"))


SMALL = {"nav_layers": (32,), "kq_dim": 20, "v_dim": 20, "att_out": 8, "lstm_hidden": 8}


def test_widening_for_comm_goal_keeps_the_policy_and_exports_with_parity(tmp_path):
    torch.manual_seed(2)
    net = DMCANet(NetConfig(**SMALL)).eval()
    wide = DMCANet(NetConfig(**SMALL, comm_goal=True)).eval()
    wide.load_state_dict(widen_for_comm_goal(net.state_dict()))
    t = {k: torch.from_numpy(v) for k, v in random_inputs(16, 10, 3, np.random.default_rng(4), "full", True).items()}
    assert t["comm"].shape == (16, 3, 12)
    with torch.no_grad():
        lg, v = net(t["ego"], t["obs"], t["obs_mask"], t["comm"][..., :10], t["comm_mask"])
        lg_w, v_w = wide(*(t[k] for k in POLICY_INPUTS))
        assert torch.equal(lg, lg_w) and torch.equal(v, v_w)  # the same policy, exactly
        wide.comm_lstm.weight_ih[:, 10:] += 0.5
        lg_moved, _ = wide(*(t[k] for k in POLICY_INPUTS))
    assert float((lg_moved - lg).abs().max()) > 1e-3  # the goal values do reach the network
    assert widen_for_comm_goal(wide.state_dict())["comm_lstm.weight_ih"].shape == (32, 12)  # idempotent
    res = export_onnx(wide, tmp_path, "g", {})
    card = json.loads(res.card.read_text())
    assert card["feature_spec"]["comm_goal"] is True and card["net_config"]["comm_goal"] is True
    for mask in ("empty", "full", "random"):
        d = _parity(wide, res.links, res.policy, 9, mask, seed=1)
        assert max(d.values()) < TOL, d
    with pytest.raises(ValueError, match="comm_goal"):
        export_onnx(wide, tmp_path, "g2", {}, feature_spec=FeatureSpec())


@pytest.mark.parametrize(
    "config",
    [
        {"k_comm": 8},  # more slots than the packing table covers: the sorted path
        {"k_comm": 1},
        {"encoder": "lstm", "k_comm": 4},  # both LSTMs (the encoder's 10 steps, the comm slots' 4)
        {"communicate": False},
    ],
    ids=["attention-k8", "attention-k1", "lstm-comm", "attention-silent"],
)
def test_policy_graph_rewrite_matches_the_network(tmp_path, config):
    """The policy graph folds normalisations and the attention's value path into other weights and packs the
    masked LSTMs by table or by sort; every variant must still compute the training network's function."""
    torch.manual_seed(11)
    net = DMCANet(NetConfig(**SMALL, **config)).eval()
    with torch.no_grad():  # offsets are mostly zero in the real buffers; make every fold do some work
        net.obs_offset.uniform_(-0.5, 0.5)
        net.comm_offset.uniform_(-0.5, 0.5)
        net.ego_offset.uniform_(-0.5, 0.5)
    res = export_onnx(net, tmp_path, "v", {})
    for batch in (1, 13):
        for mask in ("empty", "full", "random"):
            d = _parity(net, res.links, res.policy, batch, mask, seed=batch)
            assert max(d.values()) < TOL, (config, mask, d)


def test_policy_graph_reads_fewer_weights_than_the_network(exported):
    """Folding the value and output projections into the first navigation layer must shrink what a decision
    reads at batch 1 (paper widths: 1.35 M network parameters)."""
    import onnx

    net, res = exported
    model = onnx.load(str(res.policy))
    in_graph = sum(int(np.prod(t.dims)) for t in model.graph.initializer)
    in_net = sum(p.numel() for p in net.parameters())
    assert in_graph < 0.9 * in_net, (in_graph, in_net)


def test_card_extra_cannot_clobber(tmp_path):
    torch.manual_seed(0)
    net = DMCANet(NetConfig(nav_layers=(16,), kq_dim=20, v_dim=20, att_out=8, lstm_hidden=8))
    with pytest.raises(ValueError, match="clash"):
        export_onnx(net, tmp_path, "small", {"k_obs": 4})
    with pytest.raises(ValueError, match="model name"):
        export_onnx(net, tmp_path, "../evil", {})


def test_cli_errors(tmp_path):
    parser = argparse.ArgumentParser()
    export_cli.add_arguments(parser)
    with pytest.raises(UserError, match="does not exist"):
        export_cli.run(parser.parse_args(["--checkpoint", str(tmp_path / "nope.pt"), "--out", str(tmp_path)]))
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="cannot read checkpoint"):
        export_cli.run(parser.parse_args(["--checkpoint", str(bad), "--out", str(tmp_path)]))


# -- model semantics -----------------------------------------------------------------------------------------
def _inputs(B: int, seed: int = 0):
    x = random_inputs(B, 10, 3, np.random.default_rng(seed), "random")
    return {k: torch.from_numpy(v) for k, v in x.items()}


def test_sizes_follow_the_design():
    net = DMCANet(NetConfig())
    assert (net.config.kq_total, net.config.v_total) == (140, 260)
    assert net.w_q.out_features == 140 and net.w_v.out_features == 260
    n = sum(p.numel() for p in net.parameters())
    assert 1.2e6 < n < 1.5e6
    assert [m.out_features for m in net.nav if isinstance(m, torch.nn.Linear)] == [1024, 512, 512, 256]
    for buf in ("ego_scale", "obs_scale", "comm_scale"):
        assert buf in dict(net.named_buffers())


def test_masked_slots_do_not_matter():
    torch.manual_seed(0)
    net = DMCANet(NetConfig()).eval()
    t = _inputs(8)
    with torch.no_grad():
        lg, v = net(*(t[k] for k in POLICY_INPUTS))
        obs2 = torch.where(t["obs_mask"][..., None], t["obs"], torch.randn_like(t["obs"]) * 5)
        comm2 = torch.where(t["comm_mask"][..., None] > 0, t["comm"], torch.randn_like(t["comm"]) * 5)
        lg2, v2 = net(t["ego"], obs2, t["obs_mask"].float(), comm2, t["comm_mask"])
    assert torch.allclose(lg, lg2, atol=1e-5) and torch.allclose(v, v2, atol=1e-5)


def test_ego_query_equals_row0_of_full_attention():
    torch.manual_seed(1)
    net = DMCANet(NetConfig()).eval()
    t = _inputs(5)
    x = (t["obs"] - net.obs_offset) / net.obs_scale
    B, L, _ = x.shape
    H, dk, dv = net.config.heads, net.dk, net.dv
    q = net.w_q(x).reshape(B, L, H, dk).transpose(1, 2)
    k = net.w_k(x).reshape(B, L, H, dk).transpose(1, 2)
    v = net.w_v(x).reshape(B, L, H, dv).transpose(1, 2)
    attn_mask = t["obs_mask"][:, None, None, :]
    full = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
    ref = net.w_o(full[:, :, 0].reshape(B, H * dv))
    with torch.no_grad():
        assert torch.allclose(net.encode_obs(t["obs"], t["obs_mask"]), ref, atol=1e-5)


def test_aggregation_is_an_lstm_over_linked_slots_nearest_last():
    torch.manual_seed(2)
    net = DMCANet(NetConfig()).eval()
    lstm = torch.nn.LSTM(10, net.config.lstm_hidden, batch_first=True)
    with torch.no_grad():
        lstm.weight_ih_l0.copy_(net.comm_lstm.weight_ih)
        lstm.weight_hh_l0.copy_(net.comm_lstm.weight_hh)
        lstm.bias_ih_l0.copy_(net.comm_lstm.bias_ih)
        lstm.bias_hh_l0.copy_(net.comm_lstm.bias_hh)
        comm = torch.randn(1, 3, 10)
        xn = (comm - net.comm_offset) / net.comm_scale
        for w in ([1, 1, 1], [1, 0, 1], [0, 1, 0], [1, 0, 0]):
            e_c = net.aggregate(comm, torch.tensor([w], dtype=torch.float32))
            linked = [j for j in (2, 1, 0) if w[j]]  # farthest first, nearest (slot 0) last
            _, (h, _) = lstm(xn[:, linked])
            assert torch.allclose(e_c, h[0], atol=1e-6), w
        assert torch.equal(net.aggregate(comm, torch.zeros(1, 3)), torch.zeros(1, net.config.lstm_hidden))


def test_silent_net_ignores_comm():
    torch.manual_seed(0)
    net = DMCANet(NetConfig(communicate=False)).eval()
    t = _inputs(4)
    with torch.no_grad():
        a = net(t["ego"], t["obs"], t["obs_mask"], t["comm"], t["comm_mask"])
        noise, ones = torch.randn_like(t["comm"]), torch.ones_like(t["comm_mask"])
        b = net(t["ego"], t["obs"], t["obs_mask"], noise, ones)
    assert torch.equal(a[0], b[0])


def test_gumbel_straight_through_and_log_prob():
    torch.manual_seed(0)
    net = DMCANet(NetConfig())
    t = _inputs(16)
    logits = net.link_logits(t["cand"])
    g = torch.Generator().manual_seed(0)
    w = gumbel_links(logits, tau=1.0, hard=True, generator=g)
    assert w.shape == (16, 3) and set(torch.unique(w.detach()).tolist()) <= {0.0, 1.0}
    lg, _ = net(t["ego"], t["obs"], t["obs_mask"], t["comm"], w * t["comm_mask"])
    lg.sum().backward()
    assert net.link_mlp[0].weight.grad is not None and net.link_mlp[0].weight.grad.abs().sum() > 0
    soft = gumbel_links(logits.detach(), hard=False, generator=torch.Generator().manual_seed(0))
    assert ((soft > 0) & (soft < 1)).all()
    links = w.detach() > 0.5
    lp = link_log_prob(logits, links)
    ref = torch.log_softmax(logits, -1).gather(-1, links.long()[..., None])[..., 0]
    assert torch.allclose(lp, ref)


def test_checkpoint_roundtrip(tmp_path):
    torch.manual_seed(0)
    net = DMCANet(NetConfig(encoder="lstm", lstm_hidden=32))
    path = save_checkpoint(tmp_path / "c.pt", net, {"seed": 3, "recipe": {"lr": 0.1}})
    net2, meta = load_checkpoint(path)
    assert net2.config == net.config and meta == {"seed": 3, "recipe": {"lr": 0.1}}
    for (k, a), (_, b) in zip(net.state_dict().items(), net2.state_dict().items()):
        assert torch.equal(a, b), k
    # The trainer's resumable format loads too.
    torch.save({"model": net.state_dict(), "net_config": net.config.to_dict(), "wall_s": 5.0,
                "train_config": {"seed": 9}, "iteration": 4}, tmp_path / "last.pt")
    net3, meta3 = load_checkpoint(tmp_path / "last.pt")
    assert net3.config == net.config and meta3["wall_s"] == 5.0 and meta3["iteration"] == 4


def test_masked_lstms_export_as_one_lstm_node_each(exported, exported_lstm):
    """The aggregation (and the GA3C-style encoder) run as ONNX LSTM nodes, not an unrolled cell of ~20 small
    nodes per slot: the policy graph's size would otherwise grow with k_comm and k_obs."""
    import onnx

    def ops(path: Path) -> list[str]:
        return [n.op_type for n in onnx.load(str(path)).graph.node]

    dmca_ops = ops(exported[1].policy)
    assert dmca_ops.count("LSTM") == 1 and "Sigmoid" not in dmca_ops and "Tanh" not in dmca_ops
    ga3c_ops = ops(exported_lstm[1] / "ga3c.policy.onnx")
    assert ga3c_ops.count("LSTM") == 1 and "Sigmoid" not in ga3c_ops
