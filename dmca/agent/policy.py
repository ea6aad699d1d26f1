"""The one interface every navigation policy implements (DMCA, ORCA, BVC, straight-to-goal, ...).

A policy maps a batch of observations to unicycle commands. Communicating policies also choose links:
they get an ``IntentLookup`` that answers, for the selected peers only, the peer's goal, preferred speed
and heading. In-process the engine answers from its arrays; in the distributed runtime the agent node
answers with real Zenoh queries. A peer that did not answer comes back with ``ok = False`` and the policy
must treat that link as absent.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dmca.agent.observation import Observation


@dataclass
class IntentReplies:
    """Answers to intent queries, shape (A, C) where C is the number of candidate slots."""

    goal: np.ndarray
    """(A, C, 2) peer goal, m."""
    v_pref: np.ndarray
    """(A, C) peer preferred speed, m/s."""
    heading: np.ndarray
    """(A, C) peer heading, rad."""
    ok: np.ndarray
    """(A, C) bool: an answer arrived (False where not asked, dead peer or timeout)."""


IntentLookup = Callable[[np.ndarray, np.ndarray], IntentReplies]
"""``lookup(peer_ids (A, C) int64, asked (A, C) bool) -> IntentReplies``."""


@dataclass
class PolicyOutput:
    """Commands for A agents."""

    speed: np.ndarray
    """(A,) forward speed, m/s, in [0, v_pref]."""
    dpsi: np.ndarray
    """(A,) heading change this step, rad."""
    action: np.ndarray | None = None
    """(A,) discrete action index for discrete policies, else None."""
    links: np.ndarray | None = None
    """(A, C) bool: links actually made (asked and answered), None for non-communicating policies."""
    link_ids: np.ndarray | None = None
    """(A, C) int64 peer ids of the candidate slots (-1 empty)."""
    asked: np.ndarray | None = None
    """(A, C) bool: queries sent (links selected), before failures."""
    overridden: np.ndarray | None = None
    """(A,) bool: the safety layer replaced the policy's command (None: no layer ran)."""
    fallback: np.ndarray | None = None
    """(A,) bool: ... and no action of the 11 was safe, so it drove the ORCA velocity (None: no layer)."""


class Policy(ABC):
    """Batched navigation policy."""

    name: str = "policy"
    communicates: bool = False

    def reset(self, seed: int) -> None:  # noqa: B027 - optional hook
        """Start a new run; stochastic policies reseed here."""

    @abstractmethod
    def act(self, obs: Observation, lookup: IntentLookup | None = None) -> PolicyOutput:
        """Decide for every row of ``obs``."""
