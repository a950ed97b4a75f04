"""The NovaPlan planner's settings (a scenario field: `planner:`).

In its own module, free of Drake systems, so that the scenario schema can
hold it without importing the planner (novaplan_drake/planner.py).
"""

import dataclasses as dc


@dc.dataclass
class PlannerConfig:
    """Settings of the planner; the defaults are the paper's."""

    # novaplan (closed loop) or novaflow (open loop, oracle decomposition,
    # object flow only, no verification or recovery).
    method: str = "novaplan"
    # The period of the planner's update, s.
    period: float = 0.1
    # The first update waits this long, so that the camera's first frame
    # (captured at t = 0 in the same instant) is there to look at.
    start_delay: float = 0.2
    # auto (from the task structure), greedy (h = 1) or strategic.
    planning_mode: str = "auto"
    # Strategic beam search: beams kept, actions proposed per beam, videos
    # per action, and the deepest horizon searched.
    beam_width: int = 2
    actions_per_beam: int = 2
    videos_per_action: int = 4
    max_horizon: int = 4
    # Greedy: candidate actions proposed per step (each gets
    # videos_per_action rollouts).
    num_candidates: int = 2
    # Videos re-generated from the current real observation at each
    # execution step (and for recovery).
    execution_candidates: int = 8
    # NovaFlow's rejection sampling: rollouts per step.
    novaflow_rollouts: int = 4
    # A rejected grounding re-generates at most this many times.
    max_regenerations: int = 3
    # Attempts (first try + recoveries) per step, and in the episode.
    max_attempts_per_step: int = 3
    max_recoveries: int = 8
    # The episode ends after this many executed steps.
    max_steps: int = 12
    # After a motion finishes, wait this long before looking (s).
    settle_time: float = 0.6
    # Ablations.
    recovery_enabled: bool = True
    hand_flow_enabled: bool = True
    # The seed of every model call (each call derives its own).
    seed: int = 0
    # The video backend's name, for the prompt extension.
    video_backend_name: str = "twin"

    def __post_init__(self):
        self.validate()

    def validate(self):
        if self.method not in ("novaplan", "novaflow"):
            raise ValueError(f"PlannerConfig.method must be novaplan or "
                             f"novaflow, got {self.method!r}")
        if self.planning_mode not in ("auto", "greedy", "strategic"):
            raise ValueError(f"PlannerConfig.planning_mode must be auto, "
                             f"greedy or strategic, got "
                             f"{self.planning_mode!r}")
        for name in ("beam_width", "actions_per_beam", "videos_per_action",
                     "max_horizon", "num_candidates", "execution_candidates",
                     "novaflow_rollouts", "max_attempts_per_step",
                     "max_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"PlannerConfig.{name} must be at least 1, "
                                 f"got {getattr(self, name)}")
