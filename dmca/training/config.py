"""Training settings: one dataclass, one line of documentation per field (CleanRL style)."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import tomllib

from dmca.errors import UserError

COLUMN_TEACHERS = {"column_end": "nearer", "column_right": "right", "column_left": "left"}
"""aux_bc_teacher names of the parked column's teacher and the end each sends a trapped robot round
(training/column_teacher.py, ENDS)."""


LOWER_BOUNDS: dict[str, tuple[float, bool]] = {
    "threads": (1, False), "wall_time_h": (0.0, True), "iterations": (0, False), "episodes_per_iter": (1, False),
    "lr": (0.0, True), "bc_lr": (0.0, True), "teacher_lr": (0.0, True), "bc_episodes": (0, False),
    "bc_epochs": (0, False), "bc_rounds": (1, False), "checkpoint_every": (1, False), "lambda_comm": (0.0, False),
}
"""Settings that a number out of range would break (or silently disable): (bound, strict)."""


@dataclass
class TrainConfig:
    # -- run --------------------------------------------------------------------------------------------
    name: str = "dmca"
    """Model name; checkpoints go to ``out_dir/name``."""
    out_dir: str = "runs"
    """Where checkpoints, the CSV log and validation results are written."""
    seed: int = 0
    """Seed of everything (scenario draws, Gumbel/action sampling, network init)."""
    threads: int = 2
    """torch intra-op threads."""
    wall_time_h: float = 2.5
    """Stop after this many hours of wall time (resume continues from the last checkpoint)."""
    # -- network ---------------------------------------------------------------------------------------
    encoder: str = "attention"
    """'attention' (DMCA) or 'lstm' (GA3C-CADRL-style baseline)."""
    nav_layers: list = field(default_factory=lambda: [1024, 512, 512, 256])
    """Hidden widths of the navigation MLP (paper: 1024-512-512-256; smaller only for quick tests)."""
    communicate: bool = True
    """Whether the policy selects links and reads communicated states (False for ga3c)."""
    comm_goal: bool = False
    """Add the linked neighbour's goal position (ego frame) to its communicated state (DESIGN §3 experiment);
    an init_checkpoint without it is widened with zero weights, so training starts from the same policy."""
    init_checkpoint: str = ""
    """Start from this checkpoint's weights (e.g. DMCA-LC continues DMCA); empty: fresh init + warm start."""
    lambda_comm: float = 0.0
    """Reward per link made, subtracted each step (paper: 0 for DMCA, 1e-4 for DMCA-LC)."""
    exact_link_cost: bool = True
    """Credit each link's own cost by its exact gradient (lambda_comm x sum of p_link) instead of through the
    sampled return, where at 1e-4 it drowns in the navigation return's noise; same objective, less variance."""
    # -- imitation warm start --------------------------------------------------------------------------
    bc_episodes: int = 384
    """ORCA episodes collected for behaviour cloning (0 skips the warm start)."""
    bc_epochs: int = 6
    """Passes over the imitation data."""
    bc_lr: float = 1e-3
    """Adam learning rate of the warm start."""
    bc_class_weighting: bool = False
    """Weight imitation classes by inverse square-root frequency (straight-ahead dominates ORCA's labels)."""
    bc_rounds: int = 3
    """Imitation rounds: ORCA drives the first, the network drives the rest with ORCA labels (DAgger)."""
    # -- PPO -------------------------------------------------------------------------------------------
    iterations: int = 400
    """PPO iterations (each: one batch of episodes rolled out, then updated on)."""
    episodes_per_iter: int = 32
    """Episodes rolled out per iteration (batched in one engine)."""
    train_max_steps: int = 250
    """Step limit of training episodes (evaluation uses the scenario's own, 500); truncation bootstraps."""
    lr: float = 1e-4
    """Adam learning rate of PPO."""
    gamma: float = 0.99
    """Discount per step."""
    scene_gamma: dict = field(default_factory=dict)
    """Discount per step for the episodes of the named scenarios, each in (0, 1), overriding gamma there (TOML:
    ``scene_gamma = { parked_column = 0.995 }``): a longer horizon where the way home is a long detour."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip: float = 0.2
    """PPO ratio clip."""
    target_kl: float = 0.0
    """Stop a PPO update once a minibatch's KL(old || new) exceeds 1.5x this (0: off; e.g. 0.01)."""
    epochs: int = 3
    """Passes over each rollout."""
    minibatch: int = 2048
    """Samples per gradient step."""
    sample_temperature: float = 1.0
    """Temperature of the actions and links PPO samples and optimises, softmax(logits / T), in (0, 1]: 1 is the
    network's own distribution; below 1 the trained policy is a sharper one, nearer the greedy policy that
    evaluation runs (argmax, p_link > 0.5), whose choices T does not change."""
    entropy_coef: float = 0.005
    """Entropy bonus of the action distribution."""
    link_entropy_coef: float = 0.001
    """Entropy bonus of the link decisions (keeps exploring whom to ask)."""
    value_coef: float = 0.5
    """Weight of the value loss."""
    max_grad_norm: float = 0.5
    """Gradient clipping."""
    anchor_kl_coef: float = 0.0
    """Weight of KL(start || policy), actions and links, on each rollout's states, the start being
    init_checkpoint's weights, or the skill phase's when teacher_steps > 0 (0: off): holds a fine-tune near the
    model it sets out to improve."""
    anchor_min_agents: int = 0
    """The anchor acts only on agent-steps of episodes with at least this many agents, >= 0 (0: on all): frees
    the small scenes to move while the dense ones are held."""
    anchor_max_agents: int = 0
    """The anchor acts only on agent-steps of episodes with at most this many agents, >= 0 (0: no bound): the
    converse, holds the small scenes while the dense ones move."""
    episode_weight_power: float = 0.0
    """p in [0, 2]: each agent-step's policy-gradient term is weighted by (agents in its episode)^-p, the weights
    normalised to mean 1 (0: every agent-step the same, so a 30-agent circle outweighs a 4-agent one ~20x;
    1: every episode by its length alone). The critic's loss is not weighted."""
    # -- auxiliary imitation during PPO (DAgger on the learner's own states) -----------------------------
    aux_bc_coef: float = 0.0
    """Weight of the cross-entropy to a teacher's discrete action in the episodes of aux_bc_scenarios, added to
    the PPO loss (0: off). The learner drives; the teacher only labels."""
    aux_bc_teacher: str = "orca"
    """The labelling planner: 'orca' or 'bvc' (every agent-step of those episodes), or one of COLUMN_TEACHERS (only
    the robots trapped behind a parked column, with the way round its nearer end, or the end on their right /
    left: training/column_teacher.py)."""
    aux_bc_scenarios: list = field(default_factory=lambda: ["swap"])
    """Scenario names whose agent-steps the teacher labels (ORCA deadlocks on circles: keep them out)."""
    teacher_steps: int = 0
    """Before PPO: Adam steps of the skill phase (0: none), imitating aux_bc_teacher on its labelled rows of
    aux_bc_scenarios episodes while held to the starting policy everywhere else (training/skill_phase.py)."""
    teacher_rounds: int = 3
    """Skill-phase rounds; each first rolls out teacher_batches new batches with the current network driving."""
    teacher_batches: int = 1
    """Batches of episodes_per_iter episodes of aux_bc_scenarios rolled out per skill-phase round."""
    teacher_hold_batches: int = 2
    """Batches of the curriculum's episodes whose rows hold the rest of the policy (rolled out once)."""
    teacher_lr: float = 1e-4
    """Adam learning rate of the skill phase."""
    teacher_hold_coef: float = 1.0
    """Weight of KL(starting policy || policy) on the held rows against the labelled rows' cross-entropy."""
    teacher_checkpoint: str = ""
    """A trained policy (.pt) as the skill phase's teacher instead of aux_bc_teacher ('': none): its action
    distribution on every row of the phase's scenes is the target, by KL(teacher || policy). Distils what one
    model does in those scenes into another that is held to its own start everywhere else."""
    teacher_min_agents: int = 0
    """The skill phase's scenes are the aux_bc_scenarios episodes with at least this many agents, >= 0 (0: all);
    with teacher_checkpoint, the held rows are then only those of episodes with fewer agents."""
    # -- curriculum ------------------------------------------------------------------------------------
    phase1_iters: int = 60
    """Iterations with at most 4 agents (paper: simple scenarios first)."""
    phase2_max_agents: int = 20
    """Largest training episode in phase 2."""
    curriculum: str = "mixed"
    """Phase-2 scenario table: 'mixed' (paper: all scenarios) or 'dense' (weighted to dense circles, swaps) or
    'stage3' (dense up to 30 agents, random crowds, SelComm and group swap back in) or 'stage6' (over half
    the weight on 20-30-agent swaps and circles) or 'no_circles' (swaps and crowds; circles only in phase 1's
    small quarter) or 'stage12' (stage 6 with 29 % of the episodes on 4-8-agent circles) or 'stage15' /
    'stage15b' (stage 6 with random crowds of 2-30 agents weighted up, 'b' more) or 'stage16' / 'stage16b'
    (stage 6 plus two-stream crossings of 2-8 agents, 'b' twice as many) or 'stage17' (four times as many) or
    'stage32' (stage 17 with the 30-agent swap at ~13 % of the episodes instead of ~5 %) or 'stage34' / 'stage34b'
    (stage 32 plus the end of a dense swap, scenario parked_column, at ~7 % / ~14 % of the episodes) or
    'stage35' / 'stage35b' (stage 34 plus obstacle swaps of 8 and 12 robots at ~6 % / ~11 % of the episodes)."""
    train_scenario: str = ""
    """If set ('NAME', 'NAME:N' or 'NAME:N:KEY=V'), every training/imitation episode is this scenario."""
    # -- validation ------------------------------------------------------------------------------------
    validate_every: int = 10
    """Iterations between validations on the fixed scenario set (best checkpoint kept)."""
    checkpoint_every: int = 5
    """Iterations between resumable checkpoints."""
    keep_snapshots: bool = False
    """Also keep the weights at every checkpoint as RUN/snapshots/itNNNN.pt (5 MB each), for model selection."""
    extra: dict = field(default_factory=dict)
    """Free-form notes carried into the model card."""

    @staticmethod
    def load(path: str | Path) -> TrainConfig:
        """Read a .json or .toml file whose keys are fields of this class."""
        p = Path(path)
        if not p.is_file():
            raise UserError(f"config file {p} not found; pass an existing .json or .toml file")
        try:
            data = tomllib.loads(p.read_text()) if p.suffix == ".toml" else json.loads(p.read_text())
        except (ValueError, tomllib.TOMLDecodeError) as exc:
            raise UserError(f"config file {p} is not valid {p.suffix[1:] or 'json'}: {exc}") from None
        if not isinstance(data, dict):
            raise UserError(f"config file {p} must hold a table/object of settings")
        names = {f.name: f for f in dataclasses.fields(TrainConfig)}
        for key, value in data.items():
            if key not in names:
                raise UserError(f"config {p}: unknown setting {key!r}; valid: {', '.join(names)}")
            want = type(getattr(TrainConfig(), key))
            if want is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
                data[key] = value
            if not isinstance(value, want) or (want is int and isinstance(value, bool)):
                raise UserError(f"config {p}: {key} must be {want.__name__}, got {value!r}")
        for key, value in data.items():
            if isinstance(value, float) and not math.isfinite(value):
                raise UserError(f"config {p}: {key} must be a finite number, got {value!r}")
        for key, (lo, strict) in LOWER_BOUNDS.items():
            value = data.get(key)
            if value is not None and (value <= lo if strict else value < lo):
                raise UserError(f"config {p}: {key} must be {'>' if strict else '>='} {lo:g}, got {value!r}")
        cfg = TrainConfig(**data)
        from dmca.training.curriculum import CURRICULA

        if cfg.curriculum not in CURRICULA:
            raise UserError(f"config {p}: curriculum must be one of {', '.join(CURRICULA)}, got {cfg.curriculum!r}")
        if cfg.aux_bc_teacher not in ("orca", "bvc", *COLUMN_TEACHERS):
            raise UserError(f"config {p}: aux_bc_teacher must be one of orca, bvc, {', '.join(COLUMN_TEACHERS)}; got "
                            f"{cfg.aux_bc_teacher!r}")
        if cfg.anchor_kl_coef < 0 or (cfg.anchor_kl_coef > 0 and not cfg.init_checkpoint):
            raise UserError(f"config {p}: anchor_kl_coef must be >= 0 and needs init_checkpoint (the anchor)")
        if cfg.anchor_min_agents < 0:
            raise UserError(f"config {p}: anchor_min_agents must be >= 0 (0: the anchor acts on every episode), "
                            f"got {cfg.anchor_min_agents}")
        if cfg.anchor_max_agents < 0 or 0 < cfg.anchor_max_agents < cfg.anchor_min_agents:
            raise UserError(f"config {p}: anchor_max_agents must be >= 0 (0: no bound) and >= anchor_min_agents, "
                            f"got {cfg.anchor_max_agents}")
        if not 0.0 <= cfg.episode_weight_power <= 2.0:
            raise UserError(f"config {p}: episode_weight_power must be in [0, 2] (0: off), got "
                            f"{cfg.episode_weight_power}")
        if not 0.0 < cfg.sample_temperature <= 1.0:
            raise UserError(f"config {p}: sample_temperature must be in (0, 1], got {cfg.sample_temperature}")
        from dmca.sim_world.scenarios import SCENARIOS

        for scene, g in cfg.scene_gamma.items():
            if scene not in SCENARIOS:
                raise UserError(f"config {p}: scene_gamma key {scene!r} is not a scenario; valid: "
                                f"{', '.join(sorted(SCENARIOS))}")
            if isinstance(g, bool) or not isinstance(g, (int, float)) or not 0.0 < g < 1.0:
                raise UserError(f"config {p}: scene_gamma.{scene} must be a number in (0, 1), got {g!r}")
        cfg.scene_gamma = {k: float(v) for k, v in cfg.scene_gamma.items()}
        if cfg.teacher_steps < 0 or (cfg.teacher_steps > 0 and not cfg.init_checkpoint):
            raise UserError(f"config {p}: teacher_steps must be >= 0 and needs init_checkpoint (the policy it holds)")
        if cfg.teacher_steps > 0 and min(cfg.teacher_rounds, cfg.teacher_batches, cfg.teacher_hold_batches) < 1:
            raise UserError(f"config {p}: teacher_rounds, teacher_batches and teacher_hold_batches must be >= 1")
        from dmca.training.curriculum import curriculum_entries

        if cfg.teacher_steps > 0 and not curriculum_entries(cfg.curriculum, cfg.aux_bc_scenarios):
            raise UserError(f"config {p}: the skill phase draws aux_bc_scenarios from the curriculum's entries, and "
                            f"{cfg.curriculum!r} has none of {cfg.aux_bc_scenarios}; name a scenario it holds")
        if cfg.teacher_min_agents < 0:
            raise UserError(f"config {p}: teacher_min_agents must be >= 0 (0: every episode of aux_bc_scenarios), "
                            f"got {cfg.teacher_min_agents}")
        if cfg.teacher_steps > 0 and not curriculum_entries(cfg.curriculum, cfg.aux_bc_scenarios,
                                                            cfg.teacher_min_agents, cfg.phase2_max_agents):
            raise UserError(f"config {p}: no entry of {cfg.curriculum!r} for {cfg.aux_bc_scenarios} has between "
                            f"teacher_min_agents ({cfg.teacher_min_agents}) and phase2_max_agents "
                            f"({cfg.phase2_max_agents}) agents; lower teacher_min_agents")
        if cfg.teacher_checkpoint:
            if cfg.teacher_steps <= 0 or cfg.aux_bc_coef > 0:
                raise UserError(f"config {p}: teacher_checkpoint teaches in the skill phase only: set teacher_steps "
                                "> 0 and aux_bc_coef = 0")
            if not Path(cfg.teacher_checkpoint).is_file():
                raise UserError(f"config {p}: teacher_checkpoint {cfg.teacher_checkpoint!r} is not a file; give "
                                "the path of a trainer's .pt checkpoint")
        if cfg.aux_bc_coef < 0:
            raise UserError(f"config {p}: aux_bc_coef must be >= 0, got {cfg.aux_bc_coef}")
        if cfg.comm_goal and not cfg.communicate:
            raise UserError(f"config {p}: comm_goal needs communicate = true (it widens the communicated state)")
        if cfg.encoder not in ("attention", "lstm"):
            raise UserError(f"config {p}: encoder must be 'attention' or 'lstm', got {cfg.encoder!r}")
        return cfg

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
