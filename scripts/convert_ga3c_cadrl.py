"""One-off: convert the published GA3C-CADRL checkpoint (IROS18) to ONNX, write its card, record test states.

Run by hand in a virtual environment of its own (TensorFlow is pulled in; it is never a dependency of dmca)::

    python3 -m venv /work/peervenv
    /work/peervenv/bin/pip install gym-collision-avoidance scipy onnx onnxruntime
    /work/peervenv/bin/python scripts/convert_ga3c_cadrl.py docs/results/ga3c_cadrl/scenarios/*.json

Source: MIT-ACL gym-collision-avoidance 0.0.3 (PyPI, MIT licence), the checkpoint
``envs/policies/GA3C_CADRL/checkpoints/IROS18/network_01900000`` that its ``GA3CCADRLPolicy`` loads by default
(Everett, Chen, How, "Motion Planning Among Dynamic, Decision-Making Agents with Deep Reinforcement
Learning", IROS 2018). The TF graph (read from the checkpoint's ``.meta``) is::

    X (B, 138) -> Xn = (X - mean) / std;  n = int(X[:, 0])  (raw, not normalised)
    host = Xn[:, 1:5];  others = Xn[:, 5:].reshape(B, 19, 7)
    h = LSTM(64, forget_bias 1.0, gates i j f o)(others, sequence_length=n).h   (zeros when n = 0)
    z = relu(W3 relu(W2 relu(W1 [host, h])))  (68 -> 256 -> 256 -> 256)
    logits = Wp z (11),  value = Wv z (1)

The ONNX graph takes the very same 138-vector (input ``x``), so the runtime feeds what the original network was
fed; the normalisation is folded into the LSTM's input weights and the first layer. Outputs: ``logits``
(B, 11), ``probs`` (B, 11), ``value`` (B,).

It also runs the package's own simulator on the given scenario files (our JSON format, as
``/work/shared/tools/ga3c_peer`` does) and records, at sampled steps, each deciding agent's raw world state, the
observation vector the package built from it and the original network's action probabilities:
``tests/data/ga3c_cadrl/states.npz``. The tests check our feature builder and the ONNX policy against it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PEER = Path("/work/shared/tools/ga3c_peer")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
os.environ.setdefault("GYM_CONFIG_PATH", str(PEER / "ga3c_peer_config.py"))
os.environ.setdefault("GYM_CONFIG_CLASS", "Peer")
if not hasattr(np, "bool8"):
    np.bool8 = np.bool_  # gym 0.26 under numpy 2

CHECKPOINT_DIR = "IROS18"
CHECKPOINT_NAME = "network_01900000"
MAX_OTHERS = 19
"""The checkpoint's X holds 19 other agents (Reshape/shape = [-1, 19, 7] in its graph)."""
MAX_AGENTS_RECORDED = 40


def checkpoint_path() -> Path:
    import gym_collision_avoidance.envs.policies as pols

    return Path(pols.__file__).parent / "GA3C_CADRL" / "checkpoints" / CHECKPOINT_DIR / CHECKPOINT_NAME


def read_weights(ckpt: Path) -> dict[str, np.ndarray]:
    """The variables and the normalisation constants of the checkpoint, as numpy arrays."""
    import tensorflow.compat.v1 as tf
    from tensorflow.python.framework import tensor_util

    tf.disable_eager_execution()
    reader = tf.train.load_checkpoint(str(ckpt))
    names = reader.get_variable_to_shape_map()

    def var(name: str) -> np.ndarray:
        key = name if name in names else name + ":0"
        return np.asarray(reader.get_tensor(key))

    w = {k: var(k) for k in ("rnn/lstm_cell/kernel", "rnn/lstm_cell/bias", "layer1/kernel", "layer1/bias",
                             "layer2/kernel", "layer2/bias", "fullyconnected1/kernel", "fullyconnected1/bias",
                             "logits_p/kernel", "logits_p/bias", "logits_v/kernel", "logits_v/bias", "step")}
    graph = tf.Graph()
    with graph.as_default():
        tf.train.import_meta_graph(str(ckpt) + ".meta", clear_devices=True)
    consts = {n.name: tensor_util.MakeNdarray(n.attr["value"].tensor) for n in graph.as_graph_def().node
              if n.op == "Const" and n.name in ("Const", "Const_1", "Reshape/shape",
                                                "rnn/while/rnn/lstm_cell/lstm_cell/add/y")}
    w["mean"] = consts["Const"].astype(np.float32)
    w["std"] = consts["Const_1"].astype(np.float32)
    w["forget_bias"] = np.float32(consts["rnn/while/rnn/lstm_cell/lstm_cell/add/y"])
    assert list(consts["Reshape/shape"]) == [-1, MAX_OTHERS, 7], consts["Reshape/shape"]
    return w


def build_onnx(w: dict[str, np.ndarray]) -> Any:  # onnx.ModelProto (onnx is not a runtime dependency)
    """The ONNX graph of the network, weights as initialisers (float32)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    H = 64
    f32 = np.float32
    k = w["rnn/lstm_cell/kernel"].astype(f32)  # (7 + 64, 4H), TF gate order i, j, f, o
    b = w["rnn/lstm_cell/bias"].astype(f32).copy()
    gi, gj, gf, go = (slice(g * H, (g + 1) * H) for g in range(4))
    b[gf] += w["forget_bias"]  # TF's LSTMCell adds forget_bias to the f gate at run time; fold it in
    order = [gi, go, gf, gj]  # ONNX LSTM gate order i, o, f, c
    # The graph's normalisation (x - mean) / std, folded into the first layers: W ((o - m) / s) = (W / s) o - W (m / s).
    # Exact up to float rounding; the rows k >= n that TF also normalises are never read (sequence length n).
    mean, std = w["mean"].astype(np.float64), w["std"].astype(np.float64)
    m_h, s_h = mean[1:5], std[1:5]
    m_o, s_o = mean[5:12], std[5:12]
    assert np.allclose(mean[5:].reshape(MAX_OTHERS, 7), m_o) and np.allclose(std[5:].reshape(MAX_OTHERS, 7), s_o)
    k_in = k[:7].astype(np.float64)
    b = b.astype(np.float64) - (m_o / s_o) @ k_in
    k_in = k_in / s_o[:, None]
    W = np.concatenate([k_in[:, s].T for s in order], axis=0)[None].astype(f32)  # (1, 4H, 7)
    R = np.concatenate([k[7:, s].T for s in order], axis=0)[None]  # (1, 4H, H)
    B = np.concatenate([np.concatenate([b[s] for s in order]), np.zeros(4 * H)])[None].astype(f32)  # (1, 8H)
    w1 = w["layer1/kernel"].astype(np.float64)
    b1 = w["layer1/bias"].astype(np.float64) - (m_h / s_h) @ w1[:4]
    w1[:4] /= s_h[:, None]
    inits = {
        "W": W, "R": R, "B": B, "W1": w1.astype(f32), "b1": b1.astype(f32),
        "W2": w["layer2/kernel"].astype(f32), "b2": w["layer2/bias"].astype(f32),
        "W3": w["fullyconnected1/kernel"].astype(f32), "b3": w["fullyconnected1/bias"].astype(f32),
        "Wp": w["logits_p/kernel"].astype(f32), "bp": w["logits_p/bias"].astype(f32),
        "Wv": w["logits_v/kernel"].astype(f32), "bv": w["logits_v/bias"].astype(f32),
        "s0": np.array([0], np.int64), "s1": np.array([1], np.int64), "s5": np.array([5], np.int64),
        "s138": np.array([138], np.int64), "ax1": np.array([1], np.int64), "ax0": np.array([0], np.int64),
        "shape_others": np.array([-1, MAX_OTHERS, 7], np.int64),
        "one_i": np.array(1, np.int32), "max_i": np.array(MAX_OTHERS, np.int32), "one_f": np.array(1.0, f32),
    }
    n = helper.make_node
    nodes = [
        # sequence length: the raw count in x[:, 0], as TF's Cast (truncation); clipped to [1, 19] for ONNX's
        # LSTM, and the state zeroed where the count is 0 (TF's dynamic_rnn keeps its zero initial state):
        # min(n, 1) is 0 or 1 for a count n >= 0
        n("Slice", ["x", "s0", "s1", "ax1"], ["n_f"]), n("Min", ["n_f", "one_f"], ["has"]),
        n("Squeeze", ["n_f", "ax1"], ["n_f1"]), n("Cast", ["n_f1"], ["n_i"], to=TensorProto.INT32),
        n("Clip", ["n_i", "one_i", "max_i"], ["seq"]),
        n("Slice", ["x", "s1", "s5", "ax1"], ["host"]),
        n("Slice", ["x", "s5", "s138", "ax1"], ["oth"]),
        n("Reshape", ["oth", "shape_others"], ["oth3"]),
        n("Transpose", ["oth3"], ["oth_t"], perm=[1, 0, 2]),  # (19, B, 7)
        n("LSTM", ["oth_t", "W", "R", "B", "seq"], ["", "Y_h"], hidden_size=H, direction="forward"),
        n("Squeeze", ["Y_h", "ax0"], ["h_raw"]), n("Mul", ["h_raw", "has"], ["h"]),
        n("Concat", ["host", "h"], ["z0"], axis=1),
        n("Gemm", ["z0", "W1", "b1"], ["a1"]), n("Relu", ["a1"], ["z1"]),
        n("Gemm", ["z1", "W2", "b2"], ["a2"]), n("Relu", ["a2"], ["z2"]),
        n("Gemm", ["z2", "W3", "b3"], ["a3"]), n("Relu", ["a3"], ["z3"]),
        n("Gemm", ["z3", "Wp", "bp"], ["logits"]), n("Softmax", ["logits"], ["probs"], axis=1),
        n("Gemm", ["z3", "Wv", "bv"], ["v2"]), n("Squeeze", ["v2", "ax1"], ["value"]),
    ]
    graph = helper.make_graph(
        nodes, "ga3c_cadrl",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", 138])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["batch", 11]),
         helper.make_tensor_value_info("probs", TensorProto.FLOAT, ["batch", 11]),
         helper.make_tensor_value_info("value", TensorProto.FLOAT, ["batch"])],
        [numpy_helper.from_array(v, name) for name, v in inits.items()],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)],
                              producer_name="dmca scripts/convert_ga3c_cadrl.py")
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def record_states(files: list[Path], every: int, per_step: int, seed: int) -> dict[str, np.ndarray]:
    """Run the package's simulator on our scenario files; sample deciding agents' states and the original
    network's probabilities for them."""
    sys.path.insert(0, str(PEER))
    from ga3c_peer import build  # the shared peer runner's agent construction (one trial)
    from gym_collision_avoidance.envs import Config
    from gym_collision_avoidance.experiments.src.env_utils import create_env

    assert Config.MAX_NUM_OTHER_AGENTS_OBSERVED == MAX_OTHERS
    env = create_env()
    rng = np.random.RandomState(seed)
    rec: dict[str, list] = {k: [] for k in ("pos", "vel", "heading", "radius", "v_pref", "goal", "all_pos",
                                            "all_vel", "all_radius", "all_mask", "x", "probs", "scenario")}
    for fi, path in enumerate(files):
        sc = json.loads(path.read_text())
        agents = build(sc, np.random.RandomState(1000 + fi))
        env.set_agents(agents)
        env.reset()
        ags = env.unwrapped.agents
        n = len(sc["agents"])
        for step in range(sc.get("max_steps", 500)):
            if step % every == 0:
                live = [i for i in range(n) if not ags[i].is_done]
                for i in rng.permutation(live)[:per_step]:
                    a = ags[i]
                    a.sense(ags, i, None)
                    obs = a.get_observation_dict(ags)
                    vec = np.hstack([obs[s].flatten() for s in Config.STATES_IN_OBS
                                     if s not in Config.STATES_NOT_USED_IN_POLICY])[None]
                    probs = a.policy.nn.predict_p(vec)[0]
                    m = len(ags)
                    assert m <= MAX_AGENTS_RECORDED
                    pad = MAX_AGENTS_RECORDED - m
                    others = [j for j in range(m) if j != i]
                    rec["pos"].append(a.pos_global_frame.copy())
                    rec["vel"].append(a.vel_global_frame.copy())
                    rec["heading"].append(a.heading_global_frame)
                    rec["radius"].append(a.radius)
                    rec["v_pref"].append(a.pref_speed)
                    rec["goal"].append(a.goal_global_frame.copy())
                    rec["all_pos"].append(np.pad([ags[j].pos_global_frame for j in others], ((0, pad + 1), (0, 0))))
                    rec["all_vel"].append(np.pad([ags[j].vel_global_frame for j in others], ((0, pad + 1), (0, 0))))
                    rec["all_radius"].append(np.pad([ags[j].radius for j in others], (0, pad + 1)))
                    rec["all_mask"].append(np.arange(MAX_AGENTS_RECORDED) < m - 1)
                    rec["x"].append(vec[0])
                    rec["probs"].append(probs)
                    rec["scenario"].append(path.stem)
            _, _, done, _, _ = env.step(None)
            if done:
                break
        print(f"{path.stem}: {len(rec['x'])} states so far", file=sys.stderr)
    out = {k: np.asarray(v) for k, v in rec.items()}
    out["action"] = out["probs"].argmax(axis=1)
    # Synthetic 138-vectors for the graph's edge cases (n = 0 and n = 19 included), fed to the same network.
    nn = ags[0].policy.nn
    m = 200
    xs = np.zeros((m, 138))
    xs[:, 0] = np.arange(m) % (MAX_OTHERS + 1)
    xs[:, 1] = rng.uniform(0.0, 15.0, m)
    xs[:, 2] = rng.uniform(-np.pi, np.pi, m)
    xs[:, 3] = rng.uniform(0.5, 1.5, m)
    xs[:, 4] = rng.uniform(0.2, 0.5, m)
    for r in range(m):
        for k in range(int(xs[r, 0])):
            px, py = rng.uniform(-8, 8, 2)
            ro = rng.uniform(0.2, 0.5)
            xs[r, 5 + 7 * k:12 + 7 * k] = [px, py, *rng.uniform(-1, 1, 2), ro, ro + xs[r, 4],
                                           np.hypot(px, py) - ro - xs[r, 4]]
    out["x_synth"] = xs
    out["probs_synth"] = nn.predict_p(xs)
    return out


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("scenarios", nargs="*", type=Path, help="scenario JSON files to record states on")
    p.add_argument("--out", type=Path, default=ROOT / "models" / "ga3c-cadrl.onnx")
    p.add_argument("--states", type=Path, default=ROOT / "tests" / "data" / "ga3c_cadrl" / "states.npz")
    p.add_argument("--every", type=int, default=10, help="record every K steps")
    p.add_argument("--per-step", type=int, default=2, help="agents recorded per recorded step")
    args = p.parse_args()

    import onnx
    import onnxruntime as ort
    from gym_collision_avoidance.envs.policies.GA3C_CADRL.network import Actions

    ckpt = checkpoint_path()
    w = read_weights(ckpt)
    model = build_onnx(w)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(args.out))
    actions = Actions().actions
    print(f"wrote {args.out} (checkpoint step variable {int(w['step'])})", file=sys.stderr)

    agreement = None
    if args.scenarios:
        st = record_states(args.scenarios, args.every, args.per_step, seed=0)
        args.states.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(args.states, **st)
        sess = ort.InferenceSession(str(args.out), providers=["CPUExecutionProvider"])
        probs = sess.run(["probs"], {"x": st["x"].astype(np.float32)})[0]
        agreement = float(np.mean(probs.argmax(1) == st["action"]))
        ps = sess.run(["probs"], {"x": st["x_synth"].astype(np.float32)})[0]
        print(f"synthetic states: agreement {np.mean(ps.argmax(1) == st['probs_synth'].argmax(1)):.4f}, "
              f"max |dp| {np.abs(ps - st['probs_synth']).max():.2e}", file=sys.stderr)
        print(f"wrote {args.states}: {len(st['x'])} states; ONNX/TF action agreement {agreement:.4f}, "
              f"max |dp| {np.abs(probs - st['probs']).max():.2e}", file=sys.stderr)

    import gym_collision_avoidance

    try:
        from importlib.metadata import version

        pkg_version = version("gym-collision-avoidance")
    except Exception:
        pkg_version = "unknown"
    card = {
        "name": "ga3c-cadrl",
        "kind": "ga3c-cadrl",
        "description": "The published GA3C-CADRL policy (GA3C-CADRL-10, LSTM over other agents), converted "
                       "from its TensorFlow checkpoint; not trained by this project.",
        "source": {
            "package": "gym-collision-avoidance (PyPI)",
            "package_version": pkg_version,
            "repository": "https://github.com/mit-acl/gym-collision-avoidance",
            "paper": "M. Everett, Y. F. Chen, J. P. How, Motion Planning Among Dynamic, Decision-Making Agents "
                     "with Deep Reinforcement Learning, IROS 2018 (arXiv:1805.01956)",
            "checkpoint_file": str(Path(gym_collision_avoidance.__file__).parent.name / ckpt.relative_to(
                Path(gym_collision_avoidance.__file__).parent)),
            "checkpoint_name": CHECKPOINT_NAME,
            "checkpoint_step_in_name": int(CHECKPOINT_NAME.split("_")[1]),
            "checkpoint_step_variable": int(w["step"]),
        },
        "licence": "MIT (gym-collision-avoidance, Copyright (c) MIT Aerospace Controls Laboratory)",
        "converted_by": "scripts/convert_ga3c_cadrl.py",
        "graph": {"file": args.out.name, "sha256": sha256(args.out), "opset": 17,
                  "inputs": {"x": "float32 (B, 138)"},
                  "outputs": {"logits": "float32 (B, 11)", "probs": "float32 (B, 11)", "value": "float32 (B,)"}},
        "input_layout": {
            "x[0]": "n, the number of other agents observed (0..19), raw (the LSTM's sequence length)",
            "x[1:5]": "host: [dist_to_goal m, heading_ego_frame rad (heading minus goal direction), "
                      "pref_speed m/s, radius m]",
            "x[5+7k:12+7k], k < n": "other agent k in the ego frame (x toward the goal): [p_parallel, "
                                    "p_orthogonal, v_parallel, v_orthogonal, radius, radius + host radius, "
                                    "centre distance - both radii]",
            "x[5+7k:12+7k], k >= n": "zeros",
            "order": "the 19 nearest by (round(gap, 2), p_orthogonal), then fed farthest first, closest last: "
                     "sorted by (-round(gap, 2), p_orthogonal) (OtherAgentsStatesSensor, closest_last)",
            "normalisation": "inside the graph: (x - mean) / std with the checkpoint's constants, folded into the "
                             "LSTM input weights and layer1",
            "sensing": "gym-collision-avoidance evaluation: all agents (SENSING_HORIZON inf), at most 19",
        },
        "actions": {"count": 11, "table": [[float(a), float(b)] for a, b in actions],
                    "meaning": "[speed fraction of pref_speed, heading change rad]; psi += dpsi then move"},
        "fidelity": {"recorded_states": None if agreement is None else int(len(st["x"])),
                     "onnx_vs_tf_action_agreement": agreement},
    }
    card_path = args.out.with_suffix(".json")
    card_path.write_text(json.dumps(card, indent=2) + "\n")
    print(f"wrote {card_path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
