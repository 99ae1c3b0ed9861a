"""What a planner is asked: the start state and what is known of the world.

A :class:`PlanRequest` is a pure value: the mission, the UAV state at the
plan's start, the mission time of that start, the motion models of every node
and jammer (ground truth for the oracle, tracker predictions online), the
data each node still has to deliver and the longest plan worth making.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from companion.model.kinematics import KinematicState
from companion.model.mission import Mission
from companion.model.motion import MotionModel, Static, truth_models
from companion.model.radio import Channel

#: The longest plan worth making when the caller gives no time limit (s): the companion's default.
DEFAULT_MAX_DURATION_S = 600.0


@dataclass(frozen=True)
class PlanRequest:
    mission: Mission
    start: KinematicState
    t0_s: float
    nodes: tuple[MotionModel, ...]
    jammers: tuple[MotionModel, ...]
    remaining_bits: np.ndarray  # (N,) bit
    #: The time the flight has left before it gives up (s): a cold plan searches no longer horizon
    max_duration_s: float = DEFAULT_MAX_DURATION_S
    #: The caller flies a plan short of data rather than none (a flight's first plan: the vehicle holds at the start
    #: until one comes, and its replans go after the rest); else a plan collects every node's data or fails
    accept_short: bool = False
    channel: Channel = field(init=False)

    def __post_init__(self) -> None:
        if not self.max_duration_s > 0.0:
            raise ValueError(f"max_duration_s must be > 0, got {self.max_duration_s}")
        object.__setattr__(self, "channel", Channel.from_mission(self.mission))

    @property
    def node_power_w(self) -> np.ndarray:
        return np.array([n.power_w for n in self.mission.nodes])

    @property
    def jammer_power_w(self) -> np.ndarray:
        return np.array([j.power_w for j in self.mission.jammers])

    def node_positions_m(self, t_s: np.ndarray) -> np.ndarray:
        """Predicted node positions at mission times t: (T,) → (T, N, 3) m ENU."""
        t = np.atleast_1d(t_s)
        return np.stack([m.position_m(t) for m in self.nodes], axis=1)

    def jammer_positions_m(self, t_s: np.ndarray) -> np.ndarray:
        """Predicted jammer positions at mission times t: (T,) → (T, J, 3) m ENU."""
        t = np.atleast_1d(t_s)
        if not self.jammers:
            return np.zeros((t.size, 0, 3))
        return np.stack([m.position_m(t) for m in self.jammers], axis=1)

    @classmethod
    def initial(cls, mission: Mission, oracle: bool = False) -> PlanRequest:
        """The mission's start: at rest at start_m, every node's data outstanding.

        Without ``oracle`` the planner knows only the initial positions (zero
        velocity); with it, the true motion of every node and jammer.
        """
        if oracle:
            nodes, jammers = truth_models(mission)
        else:
            nodes = [Static(n.position_m) for n in mission.nodes]
            jammers = [Static(j.position_m) for j in mission.jammers]
        return cls(
            mission=mission,
            start=KinematicState.at_rest(mission.uav.start_m),
            t0_s=0.0,
            nodes=tuple(nodes),
            jammers=tuple(jammers),
            remaining_bits=np.array([n.data_bits for n in mission.nodes], dtype=float),
        )
