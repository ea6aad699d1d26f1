"""The skill phase: one skill taught by a teacher before PPO, the rest of the policy held where it starts.

Why a phase of its own (NOTES §7, stage 38): inside PPO the teacher's rows are 1-3 % of a batch, so its
cross-entropy is either too light to be learnt (stage 37: the learner agreed with 22-30 % of the labels) or, when
weighted up, a few hundred rows pull the whole network with Adam's full step and the rest of the policy falls
apart (stage 38: training success 0.93 -> 0.65-0.85 in 40-70 iterations, agreement still below a third). Here the
labelled rows get minibatches of their own, and every step also carries rows of the ordinary curriculum held to
the starting policy by KL(start || policy), so what the skill does not touch stays put.

Each round rolls out new episodes of ``aux_bc_scenarios`` (drawn from the curriculum's own entries for them) with
the current network driving and the teacher labelling (DAgger), adds them to the labelled data and fits; the held
rows are rolled out once, by the starting policy. The labels are actions: the link selector, an MLP of its own on
the candidates' states, gets no gradient here and keeps the links it had. Settings: ``TrainConfig.teacher_*``.

The teacher is a planner (a discrete label on the rows it labels, cross-entropy) or a trained policy
(``teacher_checkpoint``: its action distribution on every row, KL(teacher || policy)). The second distils what
one model does in some scenes (NOTES §7, stage 43: stage 42b's 30-agent swaps) into another held to its own start
on the rest, where the first model is the worse one.
"""

from __future__ import annotations

import copy

import numpy as np
import torch

from dmca.training.config import TrainConfig
from dmca.training.curriculum import curriculum_entries, draw_episodes, training_batch
from dmca.training.model import DMCANet
from dmca.training.rollout import Samples, rollout

LABEL_MINIBATCH = 512
"""Labelled rows per step."""
HOLD_MINIBATCH = 1024
"""Held rows per step."""
HOLD_CHECK = 8192
"""Held rows kept out of the fit to measure the drift from the starting policy (at most a fifth of them)."""
POLICY_ROWS = 65_536
"""Rows kept of each batch a policy teacher labels: it labels every agent-step, ~0.5 M in 32 episodes of 30
agents, and rows a few steps apart say nearly the same."""


def _log_probs(net: DMCANet, s: Samples) -> torch.Tensor:
    logits, _ = net(s.ego, s.obs, s.obs_mask, s.comm, s.links.float() * s.cand_mask.float())
    return torch.log_softmax(logits, -1)


def _action_log_probs(net: DMCANet, s: Samples) -> torch.Tensor:
    from dmca.training.train import anchor_log_probs  # the anchor's chunked, gradient-free pass

    return anchor_log_probs(net, s)[0]


def _kl(ref: torch.Tensor, logp: torch.Tensor) -> torch.Tensor:
    return (ref.exp() * (ref - logp)).sum(-1).mean()


def skill_phase(net: DMCANet, cfg: TrainConfig, teacher, gen: torch.Generator, log) -> dict:
    """Teach ``net`` (already at init_checkpoint) the teacher's skill in place; returns the last round's stats:
    ``agree_before`` (the round's new labels the network already followed, greedy), ``agree_after`` (the same
    rows after the fit), ``agree_start`` (the first round's ``agree_before``: the starting policy's), ``hold_kl``
    (drift from the start on held-out rows) and the row counts."""
    start = copy.deepcopy(net).requires_grad_(False)
    seed = cfg.seed * 1_000_003 + 17  # apart from PPO's batches, which use (seed, iteration)
    hold = Samples.concat([
        rollout(start, training_batch(10_000 + k, cfg.episodes_per_iter, seed, 0, cfg.phase2_max_agents, "",
                                      cfg.curriculum), cfg.train_max_steps, cfg.gamma, cfg.gae_lambda,
                cfg.lambda_comm, gen, temperature=cfg.sample_temperature)[0]
        for k in range(cfg.teacher_hold_batches)])
    policy_teacher = isinstance(teacher, DMCANet)
    if policy_teacher and cfg.teacher_min_agents > 0:
        # the teacher has the crowds of teacher_min_agents and more; the start holds the smaller ones alone
        hold = hold.index(torch.nonzero(hold.episode_agents < cfg.teacher_min_agents).squeeze(1))
    perm = torch.randperm(len(hold), generator=gen)
    n_check = min(HOLD_CHECK, len(hold) // 5)
    check, hold = hold.index(perm[:n_check]), hold.index(perm[n_check:])
    ref_hold, ref_check = _action_log_probs(start, hold), _action_log_probs(start, check)
    table = curriculum_entries(cfg.curriculum, cfg.aux_bc_scenarios, cfg.teacher_min_agents)
    if not table:
        raise ValueError(f"no entry of curriculum {cfg.curriculum!r} is one of aux_bc_scenarios {cfg.aux_bc_scenarios}"
                         f" with at least {cfg.teacher_min_agents} agents")
    opt = torch.optim.Adam(net.parameters(), lr=cfg.teacher_lr)
    labelled: list[Samples] = []
    targets: list[torch.Tensor] = []  # a policy teacher's log-probabilities on the labelled rows
    steps_per_round = max(1, cfg.teacher_steps // cfg.teacher_rounds)
    stats: dict = {}
    agree_start = 0.0
    for rnd in range(cfg.teacher_rounds):
        new = []
        for k in range(cfg.teacher_batches):
            rng = np.random.default_rng([seed, rnd, k, 2])
            scen = draw_episodes(table, rng, cfg.episodes_per_iter, cfg.phase2_max_agents)
            if policy_teacher:
                s, _ = rollout(net, scen, cfg.train_max_steps, cfg.gamma, cfg.gae_lambda, cfg.lambda_comm, gen,
                               temperature=cfg.sample_temperature)
                s = s.index(torch.randperm(len(s), generator=gen)[:POLICY_ROWS])
                targets.append(_action_log_probs(teacher, s))
                s.bc_label = targets[-1].argmax(-1)  # the teacher's greedy action, for the agreement figures
                new.append(s)
            else:
                teacher.reset(seed + 7919 * rnd + k)
                s, _ = rollout(net, scen, cfg.train_max_steps, cfg.gamma, cfg.gae_lambda, cfg.lambda_comm, gen,
                               teacher=teacher, teacher_episodes=np.ones(len(scen), dtype=bool),
                               temperature=cfg.sample_temperature)
                new.append(s.index(torch.nonzero(s.bc_label >= 0).squeeze(1)))
        fresh = Samples.concat(new)
        if len(fresh) == 0:
            raise ValueError(f"skill phase round {rnd}: the teacher labelled no rows of {cfg.aux_bc_scenarios}")
        fresh_target = torch.cat(targets[-len(new):]) if policy_teacher else None
        with torch.no_grad():
            first = _action_log_probs(net, fresh)
            before = float((first.argmax(-1) == fresh.bc_label).float().mean())
        labelled.append(fresh)
        if rnd == 0:
            agree_start = before
        data = Samples.concat(labelled)
        target = torch.cat(targets) if policy_teacher else None
        for _ in range(steps_per_round):
            i = torch.randint(len(data), (LABEL_MINIBATCH,), generator=gen)
            bl = data.index(i)
            j = torch.randint(len(hold), (HOLD_MINIBATCH,), generator=gen)
            logp = _log_probs(net, bl)
            fit = _kl(target[i], logp) if policy_teacher else torch.nn.functional.nll_loss(logp, bl.bc_label)
            loss = fit + cfg.teacher_hold_coef * _kl(ref_hold[j], _log_probs(net, hold.index(j)))
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.max_grad_norm)
            opt.step()
        with torch.no_grad():
            now = _action_log_probs(net, fresh)
            after = float((now.argmax(-1) == fresh.bc_label).float().mean())
            drift = float(_kl(ref_check, _action_log_probs(net, check)))
        stats = {"round": rnd, "labelled_rows": len(data), "new_rows": len(fresh), "agree_start": agree_start,
                 "agree_before": before, "agree_after": after, "hold_kl": drift}
        if policy_teacher:  # the fit itself on this round's new rows, KL(teacher || policy), before and after
            stats.update(teacher_kl_before=float(_kl(fresh_target, first)),
                         teacher_kl_after=float(_kl(fresh_target, now)))
        tail = (f"; KL to the teacher {stats['teacher_kl_before']:.4f} before, {stats['teacher_kl_after']:.4f} after"
               if policy_teacher else "")
        log(f"skill phase round {rnd}: {len(fresh)} new labelled rows ({len(data)} in all), the network followed "
            f"{before:.3f} of the new labels before its {steps_per_round} steps and {after:.3f} after{tail}; drift "
            f"from the start on held-out rows KL {drift:.4f}")
    return stats
