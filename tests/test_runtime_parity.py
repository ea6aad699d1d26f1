"""Parity: a lockstep distributed run (``dmca launch``: one world process and one process per robot, real
Zenoh on loopback, multicast off) equals the in-process engine on the same scenario, seed and model:
identical trajectories (max |dp| < 1e-9; in practice 0.0) and identical links at every tick.

Reference: :class:`~dmca.sim_world.engine.BatchedEngine` driven by the same :class:`OnnxDmcaPolicy`, making
ONE inference call per agent (``PerAgent`` below), exactly like the agent processes do (batch 1, one
onnxruntime thread). Batching all agents into one call is also compared and reported, but not asserted:
onnxruntime may round differently for another batch size.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dmca.agent.observation import Observation
from dmca.agent.onnx_policy import OnnxDmcaPolicy
from dmca.agent.policy import IntentLookup, Policy, PolicyOutput
from dmca.agent.safety import SafePolicy
from dmca.deploy.launch import CHILD_ENV, default_model
from dmca.sim_world.engine import BatchedEngine, EpisodeRecord
from dmca.sim_world.scenarios import build

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]


class PerAgent(Policy):
    """Runs ``policy`` once per row (batch 1), like one agent process per robot."""

    def __init__(self, policy: Policy) -> None:
        self.policy = policy
        self.communicates = policy.communicates
        self.name = policy.name

    def reset(self, seed: int) -> None:
        self.policy.reset(seed)

    def act(self, obs: Observation, lookup: IntentLookup | None = None) -> PolicyOutput:
        outs = [self.policy.act(obs.take(np.array([r])), lookup) for r in range(obs.n)]

        def cat(name: str) -> np.ndarray | None:
            if not outs or getattr(outs[0], name) is None:
                return None
            return np.concatenate([getattr(o, name) for o in outs])

        if not outs:
            return self.policy.act(obs, lookup)
        fields = ("speed", "dpsi", "action", "links", "link_ids", "asked", "overridden", "fallback")
        return PolicyOutput(**{f: cat(f) for f in fields})


def reference(scenario, model: str, comm: str, per_agent: bool, max_steps: int | None,
              safety: str = "orca") -> EpisodeRecord:
    policy: Policy = OnnxDmcaPolicy(model, link_rule=comm, threads=1)
    if safety == "orca":  # the robots' default: the same layer under the same policy
        policy = SafePolicy(policy)
    if per_agent:
        policy = PerAgent(policy)
    if max_steps is not None:
        scenario.max_steps = max_steps
    policy.reset(0)
    e = BatchedEngine([scenario])
    while not e.done:
        e.step(policy)
    return e.records()[0]


def launch(out: Path, scenario: str, n: int, model: str, comm: str, max_steps: int | None,
           safety: str = "orca") -> dict:
    argv = [sys.executable, "-m", "dmca.deploy.cli", "launch", "--scenario", scenario, "--agents", str(n),
            "--policy", "dmca", "--model", model, "--comm", comm, "--mode", "lockstep", "--out", str(out),
            "--safety", safety,
            "--fleet", f"parity-{scenario}", "--progress-every", "100",
            # generous: parity is about determinism when replies arrive (timeouts are test_runtime_faults')
            "--query-timeout-ms", "1000", "--deadline-ms", "10000"]  # fmt: skip
    if max_steps is not None:
        argv += ["--max-steps", str(max_steps)]
    import os

    p = subprocess.run(argv, capture_output=True, text=True, timeout=200, env={**os.environ, **CHILD_ENV})
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return json.loads((out / "summary.json").read_text())


def link_sets(links: np.ndarray) -> list[list[set[int]]]:
    return [[set(int(x) for x in row if x >= 0) for row in step] for step in links]


def compare(ref: EpisodeRecord, run_dir: Path) -> tuple[float, bool]:
    d = np.load(run_dir / "trajectories.npz")
    assert d["positions"].shape == ref.positions.shape, (d["positions"].shape, ref.positions.shape)
    dp = float(np.abs(d["positions"] - ref.positions).max())
    dh = float(np.abs(d["headings"] - ref.headings).max())
    same_links = ref.links is not None and link_sets(ref.links) == link_sets(d["links"][: ref.steps])
    assert np.array_equal(d["goal_step"], ref.goal_step) and np.array_equal(
        d["collision_step"], ref.collision_step
    )
    assert np.array_equal(d["n_links"], ref.n_links)
    return max(dp, dh), same_links


@pytest.mark.parametrize(
    ("scenario", "n", "comm", "max_steps", "safety"),
    [
        ("circle", 6, "learned", None, "none"),  # the model's own link selection, the bare policy
        # every candidate within 6 m queried (many replies used), the safety layer on (the robots' default)
        ("obstacle_swap", 8, "distance:6", 300, "orca"),
    ],
)
def test_distributed_lockstep_equals_in_process(tmp_path: Path, scenario: str, n: int, comm: str, max_steps,
                                                safety: str):
    model = default_model()
    summary = launch(tmp_path, scenario, n, model, comm, max_steps, safety)
    assert summary["deadline_misses"] == 0 and summary["agents_lost"] == 0
    assert summary["messages"]["queries_failed"] == 0
    assert summary["safety"]["mode"] == safety
    ref = reference(build(scenario, n=n), model, comm, per_agent=True, max_steps=max_steps, safety=safety)
    if safety == "orca":
        assert summary["safety"]["overrides"] == int(ref.n_overrides.sum())
        assert summary["safety"]["fallbacks"] == int(ref.n_fallbacks.sum())
    diff, same_links = compare(ref, tmp_path)
    assert diff < 1e-9, f"trajectories differ by {diff}"
    assert same_links, "links differ"
    assert summary["messages"]["links"] == int(ref.n_links.sum())
    assert summary["messages"]["queries_sent"] == int(ref.n_asked.sum())
    if comm != "learned":
        assert summary["messages"]["links"] > 0
    batched = reference(build(scenario, n=n), model, comm, per_agent=False, max_steps=max_steps, safety=safety)
    bd = (
        float(np.abs(batched.positions - ref.positions).max())
        if batched.positions.shape == ref.positions.shape
        else -1
    )
    print(
        f"{scenario}: distributed == per-agent reference (|dp| = {diff}); batched reference differs by {bd}"
    )


def test_comm_goal_model_runs_distributed_with_parity(tmp_path: Path):
    """A model whose communicated state holds the neighbour's goal (DESIGN §3 experiment): the goals that
    arrive over Zenoh build the same 12 values as the in-process engine's replies, tick for tick."""
    torch = pytest.importorskip("torch")
    from dmca.training.export import export_onnx
    from dmca.training.model import DMCANet, NetConfig

    torch.manual_seed(4)
    export_onnx(DMCANet(NetConfig(nav_layers=(64,), comm_goal=True)), tmp_path / "model", "goal", {})
    model = str(tmp_path / "model" / "goal.json")
    summary = launch(tmp_path / "run", "circle", 6, model, "broadcast", 120)
    assert summary["messages"]["queries_failed"] == 0 and summary["messages"]["links"] > 0
    ref = reference(build("circle", n=6), model, "broadcast", per_agent=True, max_steps=120)
    diff, same_links = compare(ref, tmp_path / "run")
    assert diff < 1e-9, f"trajectories differ by {diff}"
    assert same_links
