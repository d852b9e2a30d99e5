"""The sessions of federal training (the paper's Algorithm 1) and what they change in a step:
each round plays an Evaluation session, for the variants that train an Evaluation Module,
then a Behavior session (learning.training). Over the bus a session also has phases.
"""

from __future__ import annotations

from enum import StrEnum

from step.config import Neighbourhood


class Kind(StrEnum):
    """The two sessions of a round of Algorithm 1."""

    EVALUATION = "evaluation"  # the Behavior Module frozen and greedy; V_e learns
    BEHAVIOR = "behavior"  # the Evaluation Module frozen; policy and V_b learn


class Phase(StrEnum):
    """Where a session played over the bus stands (transport.wire.Session)."""

    PLACE = "place"  # the sample's configuration is laid out; nobody moves
    ACT = "act"  # one step of the session
    LEARN = "learn"  # the session ended with the previous step: learn from it, nobody acts


def session_neighbourhood(neighbourhood: Neighbourhood, kind: Kind | None) -> Neighbourhood:
    """Conflict avoidance in a session: none in an Evaluation session, where every agent acts
    (kind None: a formation run, the method's own neighbourhood)."""
    return "none" if kind == Kind.EVALUATION else neighbourhood
