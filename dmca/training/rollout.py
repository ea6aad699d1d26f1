"""Rollouts for training, from the batched engine and the shared feature builder (no second simulator).

Communication inside training is real where it matters: the engine's intent lookup is asked only for the
links the policy sampled, and a candidate's communicated state reaches the network only if its link was
selected (``comm_states`` zeroes the rest and the LSTM skips them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dmca.agent.features import Features, build_features, comm_states
from dmca.agent.policy import PolicyOutput
from dmca.sim_world.dynamics import ACTIONS, discrete_to_command
from dmca.sim_world.engine import BatchedEngine
from dmca.sim_world.scenario import Scenario
from dmca.training.reward import step_reward


@dataclass
class Samples:
    """Flat training samples (one row per agent-step)."""

    ego: torch.Tensor
    obs: torch.Tensor
    obs_mask: torch.Tensor
    cand: torch.Tensor
    cand_mask: torch.Tensor
    comm: torch.Tensor
    links: torch.Tensor
    action: torch.Tensor
    logp: torch.Tensor
    value: torch.Tensor
    adv: torch.Tensor
    ret: torch.Tensor
    bc_label: torch.Tensor
    """The teacher's discrete action where the auxiliary imitation labels this agent-step, else -1."""
    episode_agents: torch.Tensor | None = None
    """Agents in this agent-step's episode (TrainConfig.episode_weight_power); None in data saved without it."""

    def __len__(self) -> int:
        return int(self.ego.shape[0])

    def index(self, idx: torch.Tensor) -> Samples:
        return Samples(*[None if (v := getattr(self, f)) is None else v[idx] for f in self.__dataclass_fields__])

    @staticmethod
    def concat(chunks: list[Samples]) -> Samples:
        """One Samples of all rows; a field any chunk lacks (None) is None in the result."""
        def cat(f: str) -> torch.Tensor | None:
            vs = [getattr(c, f) for c in chunks]
            return None if any(v is None for v in vs) else torch.cat(vs)
        return Samples(*[cat(f) for f in Samples.__dataclass_fields__])


@dataclass
class RolloutStats:
    episodes: int
    agents: int
    agent_steps: int
    mean_return: float
    success_rate: float
    collision_rate: float
    links_per_agent_step: float
    mean_steps_to_goal: float


def to_tensors(feat: Features) -> tuple[torch.Tensor, ...]:
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return f(feat.ego), f(feat.obs), torch.as_tensor(feat.obs_mask), f(feat.cand), torch.as_tensor(feat.cand_mask)


def link_logp(link_logits: torch.Tensor, links: torch.Tensor, cand_mask: torch.Tensor) -> torch.Tensor:
    """Log-probability of the sampled link decisions (independent Bernoulli per real candidate)."""
    lp = torch.log_softmax(link_logits, dim=-1)
    chosen = torch.where(links, lp[..., 1], lp[..., 0])
    return (chosen * cand_mask.float()).sum(-1)


def expert_action(velocity: np.ndarray, heading: np.ndarray, v_pref: np.ndarray) -> np.ndarray:
    """The discrete action whose resulting velocity is nearest the planner's velocity (ties: smaller turn)."""
    ang = heading[:, None] + ACTIONS[None, :, 1]
    sp = ACTIONS[None, :, 0] * v_pref[:, None]
    va = np.stack([sp * np.cos(ang), sp * np.sin(ang)], axis=-1)
    d = ((va - velocity[:, None, :]) ** 2).sum(-1) + 1e-3 * np.abs(ACTIONS[None, :, 1])
    return np.argmin(d, axis=1)


def _sampled_step(net, engine: BatchedEngine, obs, feat: Features, tensors: tuple[torch.Tensor, ...],
                  generator: torch.Generator, random_link_p: float | None, communicate: bool, comm_goal: bool,
                  temperature: float = 1.0):
    """One decision of the training policy for ``obs``: links drawn from p_link (or ``random_link_p``), the
    engine asked for exactly those, the network read with the replies. Returns (link logits or None, links,
    communicated states, their mask, action logits, value), the logits divided by ``temperature``.
    ``tensors``: ``to_tensors(feat)``."""
    ego, ob, om, cand, cm = tensors
    if communicate:
        ll = net.link_logits(cand) / temperature
        p1 = torch.full(cm.shape, random_link_p) if random_link_p is not None else torch.softmax(ll, dim=-1)[..., 1]
        links_t = (torch.rand(cm.shape, generator=generator) < p1) & cm
    else:
        ll = None
        links_t = torch.zeros(cm.shape, dtype=torch.bool)
    links = links_t.numpy()
    replies = engine.lookup(feat.cand_ids, links)
    comm, cmask = comm_states(obs, feat, replies, links, comm_goal)
    comm_t = torch.as_tensor(comm, dtype=torch.float32)
    logits, value = net(ego, ob, om, comm_t, torch.as_tensor(cmask, dtype=torch.float32))
    return ll, links_t, comm_t, cmask, logits / temperature, value


def rollout(
    net: torch.nn.Module,
    scenarios: list[Scenario],
    max_steps: int,
    gamma: float | np.ndarray,
    gae_lambda: float,
    lambda_comm: float,
    generator: torch.Generator,
    expert=None,
    random_link_p: float | None = None,
    learner_executes: bool = False,
    teacher=None,
    teacher_episodes: np.ndarray | None = None,
    temperature: float = 1.0,
) -> tuple[Samples, RolloutStats]:
    """Run every scenario to its end (or ``max_steps``) with the network sampling actions and links.

    With ``expert`` (a policy with ``velocities(obs)``), the executed action is the expert's, mapped to the
    nearest discrete action (imitation data); links are then drawn with probability ``random_link_p`` so the
    network sees both linked and unlinked candidates. With ``learner_executes`` as well, the network's greedy
    action is executed and the expert's is only the label (DAgger: the data covers the learner's mistakes).

    With ``teacher`` (same interface) and ``teacher_episodes`` (bool per scenario), the network still samples
    and executes its own actions, and the agent-steps of the marked episodes get the teacher's discrete
    action in ``Samples.bc_label`` (-1 elsewhere) for the auxiliary imitation loss of PPO. A teacher with
    ``labels(obs, scenarios, episodes, agents)`` (``column_teacher.ColumnEndTeacher``) gives the discrete
    actions itself, -1 for the agents it does not teach.

    ``gamma`` is one discount for every episode or one per scenario (TrainConfig.scene_gamma).

    ``temperature`` (TrainConfig.sample_temperature): actions and links are drawn from softmax(logits / T), and
    ``Samples.logp`` is their log-probability there.
    """
    communicate = bool(getattr(net.config, "communicate", True))
    comm_goal = bool(getattr(net.config, "comm_goal", False))
    engine = BatchedEngine(scenarios, record=False)
    engine.max_steps = np.minimum(engine.max_steps, max_steps)
    B, N = engine.B, engine.N
    A_total = B * N
    cols: dict[str, list] = {k: [] for k in ("ego", "obs", "obs_mask", "cand", "cand_mask", "comm", "links",
                                              "action", "logp", "bc_label", "episode_agents")}
    crowd = torch.as_tensor(engine.agent_mask.sum(axis=1), dtype=torch.int64)
    V, R, P, TERM, IDX = [], [], [], [], []
    n_samples = 0
    total_links = 0
    while not engine.done:
        rows = np.flatnonzero(engine.active_agents().reshape(-1))
        obs = engine.observation.take(rows)
        feat = build_features(obs)
        ego, ob, om, cand, cm = to_tensors(feat)
        with torch.no_grad():
            ll, links_t, comm_t, cmask, logits, value = _sampled_step(
                net, engine, obs, feat, (ego, ob, om, cand, cm), generator, random_link_p, communicate, comm_goal,
                temperature)
            if expert is not None:
                label = expert_action(expert.velocities(obs), obs.heading, obs.v_pref)
                act_t = torch.as_tensor(label)
                act = logits.argmax(-1).numpy() if learner_executes else label
            else:
                act_t = torch.multinomial(torch.softmax(logits, -1), 1, generator=generator).squeeze(-1)
                act = act_t.numpy()
            lp = torch.log_softmax(logits, -1).gather(-1, act_t[:, None]).squeeze(-1)
            if ll is not None:
                lp = lp + link_logp(ll, links_t, cm)
        bc_label = np.full(rows.size, -1, dtype=np.int64)
        if teacher is not None and teacher_episodes is not None:
            marked = np.flatnonzero(teacher_episodes[rows // N])
            if marked.size:
                sub = obs.take(marked)
                if hasattr(teacher, "labels"):  # a teacher of one skill labels some of these agents, -1 the rest
                    bc_label[marked] = teacher.labels(sub, scenarios, rows[marked] // N, rows[marked] % N)
                else:
                    bc_label[marked] = expert_action(teacher.velocities(sub), sub.heading, sub.v_pref)
        speed, dpsi = discrete_to_command(act, obs.v_pref)
        prev_goal, prev_col = engine.at_goal.reshape(-1)[rows].copy(), engine.collided.reshape(-1)[rows].copy()
        engine.apply(rows, speed, dpsi, PolicyOutput(speed, dpsi, act, links=cmask, link_ids=feat.cand_ids,
                                                      asked=links_t.numpy()))
        arrived = engine.at_goal.reshape(-1)[rows] & ~prev_goal
        collided = engine.collided.reshape(-1)[rows] & ~prev_col
        gap = engine.gap.reshape(-1)[rows]
        nl = cmask.sum(axis=1)
        total_links += int(nl.sum())
        r = step_reward(arrived, collided, gap, nl, lambda_comm)
        for k, v in (("ego", ego), ("obs", ob), ("obs_mask", om), ("cand", cand), ("cand_mask", cm),
                     ("comm", comm_t), ("links", links_t), ("action", act_t), ("logp", lp),
                     ("bc_label", torch.as_tensor(bc_label)), ("episode_agents", crowd[rows // N])):
            cols[k].append(v)
        v_full = np.zeros(A_total, dtype=np.float32)
        r_full = np.zeros(A_total, dtype=np.float32)
        p_full = np.zeros(A_total, dtype=bool)
        t_full = np.zeros(A_total, dtype=bool)
        i_full = np.full(A_total, -1, dtype=np.int64)
        v_full[rows] = value.numpy()
        r_full[rows] = r
        p_full[rows] = True
        t_full[rows] = arrived | collided
        i_full[rows] = n_samples + np.arange(rows.size)
        n_samples += rows.size
        V.append(v_full)
        R.append(r_full)
        P.append(p_full)
        TERM.append(t_full)
        IDX.append(i_full)
    # Bootstrap the value of agents cut off by the step limit, from the state they would decide in next: links
    # drawn and asked as on every other step, so the value is read with the communicated states it was
    # trained with (a value read with nothing communicated is a different, unlinked state).
    boot = np.zeros(A_total, dtype=np.float32)
    cut = np.flatnonzero(engine.active_agents().reshape(-1) | (engine.agent_mask & ~engine.at_goal
                                                                 & ~engine.collided).reshape(-1))
    if cut.size:
        obs = engine.observation.take(cut)
        feat = build_features(obs)
        with torch.no_grad():
            *_, value = _sampled_step(net, engine, obs, feat, to_tensors(feat), generator, random_link_p,
                                      communicate, comm_goal, temperature)
        boot[cut] = value.numpy()
    T = len(V)
    V_, R_, P_, TERM_, IDX_ = (np.stack(x) for x in (V, R, P, TERM, IDX))
    adv = np.zeros_like(V_)
    gae = np.zeros(A_total, dtype=np.float32)
    ret_total = R_.sum(axis=0)
    gamma = np.repeat(np.broadcast_to(np.asarray(gamma, dtype=np.float32), (B,)), N)
    for t in range(T - 1, -1, -1):
        nxt_present = P_[t + 1] if t + 1 < T else np.zeros(A_total, dtype=bool)
        nxt_v = np.where(nxt_present, V_[t + 1] if t + 1 < T else 0.0, np.where(TERM_[t], 0.0, boot))
        delta = R_[t] + gamma * nxt_v - V_[t]
        gae = delta + gamma * gae_lambda * np.where(nxt_present, gae, 0.0)
        gae = np.where(P_[t], gae, 0.0)
        adv[t] = gae
    order = IDX_[P_]
    adv_flat = np.zeros(n_samples, dtype=np.float32)
    val_flat = np.zeros(n_samples, dtype=np.float32)
    adv_flat[order] = adv[P_]
    val_flat[order] = V_[P_]
    cat = {k: torch.cat(v) for k, v in cols.items()}
    adv_t = torch.as_tensor(adv_flat)
    val_t = torch.as_tensor(val_flat)
    samples = Samples(**cat, value=val_t, adv=adv_t, ret=adv_t + val_t)
    real = engine.agent_mask
    n_agents = int(real.sum())
    arrived_all = engine.at_goal & real
    stats = RolloutStats(
        episodes=B,
        agents=n_agents,
        agent_steps=n_samples,
        mean_return=float(ret_total[real.reshape(-1)].mean()),
        success_rate=float(arrived_all.sum() / n_agents),
        collision_rate=float((engine.collided & real).sum() / n_agents),
        links_per_agent_step=total_links / max(n_samples, 1),
        mean_steps_to_goal=float(engine.goal_step[arrived_all].mean()) if arrived_all.any() else float("nan"),
    )
    return samples, stats


def evaluate_greedy(net: torch.nn.Module, scenarios: list[Scenario]) -> dict:
    """Greedy actions and p_link > 0.5 links on full-length episodes: success, collisions, time, links."""
    communicate = bool(getattr(net.config, "communicate", True))
    comm_goal = bool(getattr(net.config, "comm_goal", False))
    engine = BatchedEngine(scenarios, record=False)
    links_total = 0
    steps_total = 0
    while not engine.done:
        rows = np.flatnonzero(engine.active_agents().reshape(-1))
        obs = engine.observation.take(rows)
        feat = build_features(obs)
        ego, ob, om, cand, cm = to_tensors(feat)
        with torch.no_grad():
            if communicate:
                links = ((torch.softmax(net.link_logits(cand), -1)[..., 1] > 0.5) & cm).numpy()
            else:
                links = np.zeros(cm.shape, dtype=bool)
            replies = engine.lookup(feat.cand_ids, links)
            comm, cmask = comm_states(obs, feat, replies, links, comm_goal)
            logits, _ = net(ego, ob, om, torch.as_tensor(comm, dtype=torch.float32),
                            torch.as_tensor(cmask, dtype=torch.float32))
        act = logits.argmax(-1).numpy()
        speed, dpsi = discrete_to_command(act, obs.v_pref)
        links_total += int(cmask.sum())
        steps_total += rows.size
        engine.apply(rows, speed, dpsi)
    real = engine.agent_mask
    ok = engine.at_goal & real
    per_ep_all = ok.sum(1) == real.sum(1)
    makespan = np.where(per_ep_all, np.where(ok, engine.goal_step, 0).max(1), -1)
    return {
        "success_rate": float(ok.sum() / real.sum()),
        "collision_rate": float((engine.collided & real).sum() / real.sum()),
        "all_arrived": float(per_ep_all.mean()),
        "makespan": float(makespan[per_ep_all].mean()) if per_ep_all.any() else float("nan"),
        "links_per_agent_step": links_total / max(steps_total, 1),
    }
