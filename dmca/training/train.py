"""End-to-end training of DMCA: ORCA imitation warm start, then PPO with the paper's reward.

Why PPO and not the paper's GA3C: GA3C is asynchronous actor-critic built around many CPU actors feeding a
GPU learner; on a 2-core machine there is nothing to be asynchronous with. PPO on large synchronous batches
from the batched engine reuses each rollout for several epochs, which is what buys sample efficiency here,
and its clipped ratio keeps the imitation warm start from being destroyed by the first noisy updates.

How the link selector learns from the navigation return: each link decision is a Bernoulli action drawn
from ``p_link`` and is part of the PPO action (its log-probability is added to the action's). The return it
is credited with is the navigation return minus ``lambda_comm`` per link, so links that help navigation are
reinforced and, for DMCA-LC, useless ones are discouraged. (The paper back-propagates through a
straight-through Gumbel-Softmax instead; the score-function form is unbiased and needs no temperature.)

Two optional terms of the PPO loss, both off by default (docs/results/NOTES.md, stage 7): a KL anchor to the
weights a fine-tune starts from (``anchor_kl_coef``), which keeps long fine-tunes from drifting down, and an
auxiliary imitation of a planner on the learner's own states (``aux_bc_coef``; tried with ORCA in swaps, it
made the swaps worse).

Reads top to bottom: settings → warm start → loop {rollout → GAE → PPO epochs → log → validate → save}.
"""

from __future__ import annotations

import csv
import json
import math
import signal
import sys
import time
from pathlib import Path

import numpy as np
import torch

from dmca.signals import on_stop_signals
from dmca.sim_world.dynamics import N_ACTIONS
from dmca.training.config import COLUMN_TEACHERS, TrainConfig
from dmca.training.curriculum import imitation_batch, training_batch, validation_set
from dmca.training.model import DMCANet, NetConfig, widen_for_comm_goal
from dmca.training.rollout import Samples, evaluate_greedy, link_logp, rollout

LOG_FIELDS = ["iteration", "phase", "wall_s", "agent_steps", "rollout_s", "update_s", "mean_return",
              "success_rate", "collision_rate", "links_per_agent_step", "steps_to_goal", "policy_loss",
              "value_loss", "entropy", "val_success", "val_collision", "val_makespan", "val_links", "approx_kl",
              "update_epochs", "bc_loss", "bc_agree", "anchor_kl"]


class Progress:
    """A one-line progress bar on stderr."""

    def __init__(self, total: int, label: str, start: int = 0, deadline_s: float | None = None):
        """``start``: items already done before this process (a resumed run); ``deadline_s``: seconds from now
        after which the work stops anyway (a wall-time budget), so the ETA never runs past it."""
        self.total, self.label, self.start, self.t0 = total, label, start, time.time()
        self.deadline_s = deadline_s

    def update(self, done: int, note: str = "") -> None:
        frac = done / max(self.total, 1)
        bar = "#" * int(30 * frac)
        el = time.time() - self.t0
        rate = (done - self.start) / el if el > 0 else 0.0
        eta = (self.total - done) / rate if rate > 0 else 0.0
        if self.deadline_s is not None:
            eta = max(min(eta, self.deadline_s - el), 0.0)
        sys.stderr.write(f"\r{self.label} [{bar:<30}] {done}/{self.total} {el:6.0f}s eta {eta:6.0f}s {note}   ")
        sys.stderr.flush()
        if done >= self.total:
            sys.stderr.write("\n")


def make_net(cfg: TrainConfig) -> DMCANet:
    torch.manual_seed(cfg.seed)
    return DMCANet(NetConfig(encoder=cfg.encoder, communicate=cfg.communicate, nav_layers=tuple(cfg.nav_layers),
                             comm_goal=cfg.comm_goal))


def init_state(cfg: TrainConfig, path: str = "") -> dict[str, torch.Tensor]:
    """init_checkpoint's weights (or ``path``'s) for this run's net (widened, function-preserving, for comm_goal)."""
    state = torch.load(path or cfg.init_checkpoint, weights_only=False)["model"]
    return widen_for_comm_goal(state) if cfg.comm_goal else state


@torch.no_grad()
def anchor_log_probs(anchor: DMCANet, s: Samples, chunk: int = 8192,
                     temperature: float = 1.0) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The anchor's action log-probabilities (n, 11) and link log-probabilities (n, K_comm, 2) on the samples,
    at the sampling temperature (TrainConfig.sample_temperature)."""
    acts, links = [], []
    for start in range(0, len(s), chunk):
        b = s.index(torch.arange(start, min(start + chunk, len(s))))
        logits, _ = anchor(b.ego, b.obs, b.obs_mask, b.comm, b.links.float() * b.cand_mask.float())
        acts.append(torch.log_softmax(logits / temperature, -1))
        if anchor.config.communicate:
            links.append(torch.log_softmax(anchor.link_logits(b.cand) / temperature, -1))
    return torch.cat(acts), (torch.cat(links) if links else None)


def ppo_update(net: DMCANet, opt: torch.optim.Optimizer, s: Samples, cfg: TrainConfig,
               gen: torch.Generator, anchor: DMCANet | None = None) -> dict:
    raw = s.adv
    exact = cfg.exact_link_cost and cfg.lambda_comm > 0.0 and net.config.communicate
    if exact:
        # The immediate link cost leaves the score-function advantage and enters as its exact gradient
        # below (see TrainConfig.exact_link_cost); later steps' link costs stay in the return.
        raw = raw + cfg.lambda_comm * (s.links & s.cand_mask).sum(-1).float()
    sigma = raw.std() + 1e-8
    adv = (raw - raw.mean()) / sigma
    if cfg.episode_weight_power > 0 and s.episode_agents is not None:
        # A positive weight per row scales its clipped surrogate by the same factor, so weighting the
        # advantage is weighting the row's policy-gradient term.
        w = s.episode_agents.to(adv.dtype) ** -cfg.episode_weight_power
        adv = adv * (w / w.mean())
    n = len(s)
    stats = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0}
    bc_on = cfg.aux_bc_coef > 0 and bool((s.bc_label >= 0).any())
    if bc_on:
        stats.update(bc_loss=0.0, bc_agree=0.0)
    count, bc_n = 0, 0
    if anchor is not None:
        ref_act, ref_link = anchor_log_probs(anchor, s, temperature=cfg.sample_temperature)
        stats["anchor_kl"] = 0.0
        held = torch.ones(n, dtype=torch.bool)
        if cfg.anchor_min_agents > 0 or cfg.anchor_max_agents > 0:
            if s.episode_agents is None:
                raise ValueError("anchor_min_agents / anchor_max_agents need the samples' episode_agents")
            if cfg.anchor_min_agents > 0:
                held &= s.episode_agents >= cfg.anchor_min_agents
            if cfg.anchor_max_agents > 0:
                held &= s.episode_agents <= cfg.anchor_max_agents
    kl_sum, kl_n, epochs_run, stopped = 0.0, 0, 0.0, False
    batches = max(math.ceil(n / cfg.minibatch), 1)
    for _ in range(cfg.epochs):
        if stopped:
            break
        perm = torch.randperm(n, generator=gen)
        for start in range(0, n, cfg.minibatch):
            idx = perm[start : start + cfg.minibatch]
            b = s.index(idx)
            logits, value = net(b.ego, b.obs, b.obs_mask, b.comm, b.links.float() * b.cand_mask.float())
            logp_all = torch.log_softmax(logits / cfg.sample_temperature, -1)
            logp = logp_all.gather(-1, b.action[:, None]).squeeze(-1)
            ent = -(logp_all.exp() * logp_all).sum(-1).mean()
            link_ent = torch.zeros(())
            link_cost = torch.zeros(())
            if net.config.communicate:
                ll = net.link_logits(b.cand) / cfg.sample_temperature
                logp = logp + link_logp(ll, b.links, b.cand_mask)
                lpl = torch.log_softmax(ll, -1)
                link_ent = (-(lpl.exp() * lpl).sum(-1) * b.cand_mask.float()).sum(-1).mean()
                if exact:
                    # d/dp of the expected immediate cost lambda * sum_j p_j, on the advantages' scale.
                    link_cost = (lpl[..., 1].exp() * b.cand_mask.float()).sum(-1).mean()
            log_ratio = logp - b.logp
            ratio = torch.exp(log_ratio)
            with torch.no_grad():  # the low-variance estimator E[(r - 1) - log r] of KL(old || new)
                kl = float(((ratio - 1) - log_ratio).mean())
            kl_sum, kl_n = kl_sum + kl, kl_n + 1
            if cfg.target_kl > 0 and kl > 1.5 * cfg.target_kl:
                # this minibatch shows the policy already left the trust region: stop before stepping further
                stopped = True
                break
            epochs_run += 1 / batches
            a = adv[idx]
            pg = -torch.min(ratio * a, torch.clamp(ratio, 1 - cfg.clip, 1 + cfg.clip) * a).mean()
            vl = 0.5 * ((value - b.ret) ** 2).mean()
            loss = pg + cfg.value_coef * vl - cfg.entropy_coef * ent - cfg.link_entropy_coef * link_ent
            if exact:
                loss = loss + (cfg.lambda_comm / sigma) * link_cost
            if anchor is not None:
                # KL(anchor || policy) of the action and of each real candidate's link decision
                # averaged over the held rows only (anchor_min/max_agents), so the weight keeps its meaning there
                ra, h = ref_act[idx], held[idx].to(logp_all.dtype)
                per_row = (ra.exp() * (ra - logp_all)).sum(-1)
                if ref_link is not None:
                    rl = ref_link[idx]
                    lkl = (rl.exp() * (rl - lpl)).sum(-1)
                    per_row = per_row + (lkl * b.cand_mask.float()).sum(-1)
                akl = (per_row * h).sum() / h.sum().clamp(min=1.0)
                loss = loss + cfg.anchor_kl_coef * akl
                stats["anchor_kl"] += float(akl.detach())
            if bc_on:
                # DAgger during PPO: on the learner's own states the teacher's action is the label; minibatches
                # without labelled rows add nothing.
                lab = b.bc_label >= 0
                if lab.any():
                    bc = torch.nn.functional.cross_entropy(logits[lab], b.bc_label[lab])
                    loss = loss + cfg.aux_bc_coef * bc * lab.float().mean()
                    stats["bc_loss"] += float(bc.detach())
                    stats["bc_agree"] += float((logits[lab].argmax(-1) == b.bc_label[lab]).float().mean())
                    bc_n += 1
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.max_grad_norm)
            opt.step()
            stats["policy_loss"] += float(pg.detach())
            stats["value_loss"] += float(vl.detach())
            stats["entropy"] += float(ent.detach())
            count += 1
    out = {k: v / max(bc_n if k.startswith("bc_") else count, 1) for k, v in stats.items()}
    out["approx_kl"] = kl_sum / max(kl_n, 1)
    out["update_epochs"] = epochs_run  # fraction of cfg.epochs' minibatch steps taken, in epochs
    return out


def make_teacher(cfg: TrainConfig):
    """The planner that labels the auxiliary imitation (TrainConfig.aux_bc_teacher), or the skill phase's
    teacher policy (TrainConfig.teacher_checkpoint), a network of this run's shape with that checkpoint's weights."""
    if cfg.teacher_checkpoint:
        net = make_net(cfg)
        net.load_state_dict(init_state(cfg, cfg.teacher_checkpoint))
        return net.requires_grad_(False)
    if cfg.aux_bc_teacher in COLUMN_TEACHERS:
        from dmca.training.column_teacher import ColumnEndTeacher

        teacher = ColumnEndTeacher(COLUMN_TEACHERS[cfg.aux_bc_teacher])
        teacher.reset(cfg.seed)
        return teacher
    if cfg.aux_bc_teacher == "bvc":
        from dmca.agent.bvc import BvcPolicy

        return BvcPolicy()
    from dmca.agent.orca import OrcaPolicy

    teacher = OrcaPolicy()
    teacher.reset(cfg.seed)
    return teacher


def warm_start(net: DMCANet, cfg: TrainConfig, gen: torch.Generator, log, state_path: Path | None = None,
               stop=None) -> bool:
    """Imitation of ORCA, each velocity mapped to the nearest discrete action, with DAgger rounds.

    Round 0 lets ORCA drive; later rounds let the network drive and keep ORCA's choice as the label, so the
    data covers the states the learner actually reaches. The value head is fitted to Monte Carlo returns.

    With ``state_path``, everything the next round needs (weights, optimiser, both random streams, the data so
    far) is saved there after each round, and a file already there is continued from, so a run stopped during
    the warm start loses at most one round. ``stop`` (a :class:`_StopRequest`) ends it after the running round.
    Returns whether every round is done.
    """
    from dmca.agent.orca import OrcaPolicy

    expert = OrcaPolicy()
    expert.reset(cfg.seed)
    rounds = max(1, cfg.bc_rounds)
    per_round = max(1, cfg.bc_episodes // rounds)
    chunks: list[Samples] = []
    opt = torch.optim.Adam(net.parameters(), lr=cfg.bc_lr)
    first = 0
    if state_path is not None and state_path.exists():
        ws = torch.load(state_path, weights_only=False)
        net.load_state_dict(ws["model"])
        opt.load_state_dict(ws["optimizer"])
        gen.set_state(ws["generator"])
        expert.rng_state = ws["expert_rng"]
        chunks = [Samples(**c) for c in ws["chunks"]]
        first = ws["round"] + 1
        log(f"imitation resumed after round {ws['round']}")
    for rnd in range(first, rounds):
        scen = imitation_batch(per_round, cfg.seed + 7919 * rnd, cfg.train_scenario)
        bar = Progress(len(scen), f"imitation data, round {rnd}")
        succ = []
        for i in range(0, len(scen), 32):
            s, st = rollout(net, scen[i : i + 32], cfg.train_max_steps, cfg.gamma, 1.0, cfg.lambda_comm, gen,
                            expert=expert, random_link_p=0.5, learner_executes=rnd > 0)
            chunks.append(s)
            succ.append(st.success_rate)
            bar.update(min(i + 32, len(scen)), f"success {np.mean(succ):.2f}")
        log(f"imitation round {rnd}: {'learner' if rnd else 'orca'} drove, success {np.mean(succ):.3f}")
        data = Samples.concat(chunks)
        n = len(data)
        # Going straight dominates ORCA's labels; the rare avoidance actions are the ones that matter, so
        # optionally classes are weighted by inverse square-root frequency (clipped). Off by default: the
        # shipped models were trained without it.
        freq = torch.bincount(data.action, minlength=N_ACTIONS).float() / n
        class_w = (freq.clamp_min(1e-3) ** -0.5).clamp(max=20.0)
        class_w = class_w / (class_w * freq).sum() if cfg.bc_class_weighting else None
        epochs = cfg.bc_epochs if rnd == 0 else max(1, cfg.bc_epochs // 2)
        bar = Progress(epochs, f"imitation fit ({n} samples)")
        for ep in range(epochs):
            perm = torch.randperm(n, generator=gen)
            tot, acc, cnt = 0.0, 0.0, 0
            for start in range(0, n, cfg.minibatch):
                b = data.index(perm[start : start + cfg.minibatch])
                logits, value = net(b.ego, b.obs, b.obs_mask, b.comm, b.links.float() * b.cand_mask.float())
                # ret = adv + value with lambda = 1: the Monte Carlo return (bootstrapped at truncation).
                ce = torch.nn.functional.cross_entropy(logits, b.action, weight=class_w)
                loss = ce + 0.5 * ((value - b.ret) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
                opt.step()
                tot += float(loss.detach())
                acc += float((logits.argmax(-1) == b.action).float().mean())
                cnt += 1
            bar.update(ep + 1, f"loss {tot / cnt:.3f} acc {acc / cnt:.3f}")
            log(f"imitation round {rnd} epoch {ep}: loss {tot / cnt:.4f} accuracy {acc / cnt:.3f}")
        if state_path is not None and rnd + 1 < rounds:
            ws = {"round": rnd, "model": net.state_dict(), "optimizer": opt.state_dict(), "generator": gen.get_state(),
                  "expert_rng": expert.rng_state,
                  "chunks": [{f: getattr(c, f) for f in Samples.__dataclass_fields__} for c in chunks]}
            torch.save(ws, state_path.with_suffix(".tmp"))
            state_path.with_suffix(".tmp").replace(state_path)
        if stop is not None and stop.signal_name and rnd + 1 < rounds:
            log(f"imitation stopped by {stop.signal_name} after round {rnd}")
            return False
    return True


class _StopRequest:
    """SIGINT / SIGTERM during training: finish the running iteration, save ``last.pt``, return (during the
    imitation warm start: finish the running round, save ``warm_start.pt``, return); a second signal stops at
    once, unsaved. Installed by :func:`dmca.signals.on_stop_signals`, so ``kill -INT`` also reaches a run
    started in the background."""

    def __init__(self) -> None:
        self.signal_name = ""

    def __call__(self, signum: int) -> None:
        if self.signal_name:
            raise KeyboardInterrupt
        self.signal_name = signal.Signals(signum).name
        print(f"\ndmca train: {self.signal_name} received, stopping after this iteration "
              "(signal again to stop now, unsaved)", file=sys.stderr, flush=True)


def train(cfg: TrainConfig, resume: bool = False, max_iterations: int | None = None) -> Path:
    """Train; returns the run directory (``best.pt`` there is the model to export). SIGINT or SIGTERM stops
    it after the running iteration with ``last.pt`` saved, so ``--resume`` continues exactly there."""
    stop = _StopRequest()
    with on_stop_signals(stop):
        return _train(cfg, resume, max_iterations, stop)


def _train(cfg: TrainConfig, resume: bool, max_iterations: int | None, stop: _StopRequest) -> Path:
    torch.set_num_threads(cfg.threads)
    run = Path(cfg.out_dir) / cfg.name
    run.mkdir(parents=True, exist_ok=True)
    ckpt_path, best_path, log_path = run / "last.pt", run / "best.pt", run / "log.csv"
    warm_path = run / "warm_start.pt"  # the imitation rounds done so far, until PPO's first checkpoint
    text_log = open(run / "train.log", "a")

    def log(msg: str) -> None:
        text_log.write(f"{time.strftime('%H:%M:%S')} {msg}\n")
        text_log.flush()

    net = make_net(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    start_iter, best, wall_before = 0, -math.inf, 0.0
    if resume and ckpt_path.exists():
        ck = torch.load(ckpt_path, weights_only=False)
        net.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        gen.set_state(ck["generator"])
        start_iter, best, wall_before = ck["iteration"], ck["best"], ck["wall_s"]
        log(f"resumed at iteration {start_iter} (best validation {best:.3f})")
    else:
        (run / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
        if log_path.exists():
            log_path.unlink()
        if cfg.init_checkpoint:
            net.load_state_dict(init_state(cfg))
            log(f"initialised from {cfg.init_checkpoint}")
            if cfg.teacher_steps > 0:  # a run stopped during it starts it again: it takes minutes, not hours
                from dmca.training.skill_phase import skill_phase

                t_skill = time.time()
                skill_phase(net, cfg, make_teacher(cfg), gen, log)
                wall_before = time.time() - t_skill
                torch.save({"model": net.state_dict(), "iteration": 0, "best": -math.inf, "wall_s": wall_before,
                            "net_config": net.config.to_dict(), "train_config": cfg.to_dict()}, run / "skill_phase.pt")
        elif cfg.bc_episodes > 0:
            if not resume and warm_path.exists():
                warm_path.unlink()
            if not warm_start(net, cfg, gen, log, warm_path, stop):
                print(f"dmca train: stopped by {stop.signal_name} during the imitation warm start; {warm_path} "
                      "saved, continue with --resume", file=sys.stderr, flush=True)
                text_log.close()
                return run
            opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    new_log = not log_path.exists()
    fields = LOG_FIELDS
    if not new_log:  # a run resumed from an older version keeps its log's columns
        with open(log_path, newline="") as f:
            fields = next(csv.reader(f), None) or LOG_FIELDS
    csv_file = open(log_path, "a", newline="")
    writer = csv.DictWriter(csv_file, fieldnames=fields, extrasaction="ignore")
    if new_log:
        writer.writeheader()
    t0 = time.time()
    val_scen = validation_set()
    teacher = make_teacher(cfg) if cfg.aux_bc_coef > 0 else None
    anchor = None
    if cfg.anchor_kl_coef > 0:  # rebuilt from the file on resume, so a resumed run pulls towards the same point
        anchor = make_net(cfg)
        # after a skill phase PPO is held where it starts, with the skill, not where the phase started
        anchor.load_state_dict(torch.load(run / "skill_phase.pt", weights_only=False)["model"]
                               if cfg.teacher_steps > 0 else init_state(cfg))
        anchor.requires_grad_(False)
    end_iter = cfg.iterations if max_iterations is None else min(cfg.iterations, start_iter + max_iterations)
    bar = Progress(end_iter, "ppo", start=start_iter, deadline_s=cfg.wall_time_h * 3600 - wall_before)

    def save(path: Path, it: int, resumable: bool = True) -> None:
        ck = {"model": net.state_dict(), "iteration": it, "best": best, "wall_s": wall_before + time.time() - t0,
              "net_config": net.config.to_dict(), "train_config": cfg.to_dict()}
        if resumable:
            ck.update(optimizer=opt.state_dict(), generator=gen.get_state())
        torch.save(ck, path.with_suffix(".tmp"))
        path.with_suffix(".tmp").replace(path)
        if path == ckpt_path and warm_path.exists():
            warm_path.unlink()

    snap_dir = run / "snapshots"  # for scripts/select_checkpoint.py and scripts/average_checkpoints.py
    done = start_iter  # iterations completed (the next one to run on resume)
    for it in range(start_iter, end_iter):
        if stop.signal_name:
            break
        if (time.time() - t0 + wall_before) > cfg.wall_time_h * 3600:
            log("wall-time budget reached")
            break
        phase = 1 if it < cfg.phase1_iters else 2
        scen = training_batch(it, cfg.episodes_per_iter, cfg.seed, cfg.phase1_iters, cfg.phase2_max_agents,
                              cfg.train_scenario, cfg.curriculum)
        tr = time.time()
        kinds = [sc.name.split("-")[0] for sc in scen]
        marked = None
        if teacher is not None:
            teacher.reset(cfg.seed * 100_003 + it)  # per iteration, so a resumed run labels exactly the same
            marked = np.array([k in cfg.aux_bc_scenarios for k in kinds])
        gamma = np.array([cfg.scene_gamma.get(k, cfg.gamma) for k in kinds])
        samples, st = rollout(net, scen, cfg.train_max_steps, gamma, cfg.gae_lambda, cfg.lambda_comm, gen,
                              teacher=teacher, teacher_episodes=marked, temperature=cfg.sample_temperature)
        tu = time.time()
        upd = ppo_update(net, opt, samples, cfg, gen, anchor)
        te = time.time()
        row = {"iteration": it, "phase": phase, "wall_s": round(wall_before + te - t0, 1),
               "agent_steps": st.agent_steps, "rollout_s": round(tu - tr, 2), "update_s": round(te - tu, 2),
               "mean_return": round(st.mean_return, 4), "success_rate": round(st.success_rate, 4),
               "collision_rate": round(st.collision_rate, 4),
               "links_per_agent_step": round(st.links_per_agent_step, 4),
               "steps_to_goal": round(st.mean_steps_to_goal, 1), **{k: round(v, 5) for k, v in upd.items()}}
        if (it + 1) % cfg.validate_every == 0 or it + 1 == end_iter:
            v = evaluate_greedy(net, val_scen)
            row.update(val_success=round(v["success_rate"], 4), val_collision=round(v["collision_rate"], 4),
                       val_makespan=round(v["makespan"], 1), val_links=round(v["links_per_agent_step"], 4))
            score = v["success_rate"] - v["collision_rate"] - 1e-4 * (0 if math.isnan(v["makespan"])
                                                                      else v["makespan"])
            if score > best:
                best = score
                save(best_path, it + 1)
                log(f"iteration {it}: new best validation {v}")
        writer.writerow(row)
        csv_file.flush()
        bar.update(it + 1, f"ret {st.mean_return:+.2f} succ {st.success_rate:.2f} "
                           f"coll {st.collision_rate:.2f} links {st.links_per_agent_step:.2f}")
        done = it + 1
        if done % cfg.checkpoint_every == 0:
            save(ckpt_path, done)
            if cfg.keep_snapshots:
                snap_dir.mkdir(exist_ok=True)
                save(snap_dir / f"it{done:04d}.pt", done, resumable=False)
    save(ckpt_path, done)
    if not best_path.exists():
        save(best_path, done)
    if stop.signal_name:
        log(f"stopped by {stop.signal_name} after iteration {done}")
        print(f"dmca train: stopped by {stop.signal_name} after {done} iterations; {ckpt_path} saved, continue "
              "with --resume", file=sys.stderr, flush=True)
    csv_file.close()
    text_log.close()
    return run
