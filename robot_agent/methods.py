"""The evaluation's methods (docs/suite.md) by name, each a controller of one interface.

Every method is decentralized (its own scan and odometry only) and its controller is a
robot_agent.controller_protocol.ControllerProtocol: `step(scan, pose, *, scan_pose=None, t=None)
-> StepResult` (callers pass scan_pose and t by keyword), `learn()`, `set_goal(goal)`,
`barrier_snapshot()` (None without a learned barrier), `barrier_in_use(scan, scan_pose)` (None
without a barrier), `close()`, and `settings` (a ControllerSettings; `.nmpc.dt` is the control
period). A method is a base configuration; flat overrides (the scenario's [agent] table, the
agent's --flags) go on top of it.

- nmpc_lbf: the project's defaults, ControllerSettings().
- paper: the paper's configuration, everything else as nmpc_lbf: its NLP solved to convergence
  (solver ipopt; nmpc_lbf solves by real-time iteration), its labeling
  |d_rs - d_lidar| - delta along each ray ("paper") on S = 50 samples on every ray (nmpc_lbf: 25 on
  every second ray), its
  training (20 full-batch Adam steps on the newest scan; nmpc_lbf: Levenberg-Marquardt steps),
  its order (train on the scan, then solve: Algorithm 1) and its cost without
  the project's deadlock breaking (detour_angle 0, side_bias 0), without its local planner
  (planner "none": the NMPC heads straight for the goal), without tracked moving obstacles
  (track_slots 0), with its soft condition (slack_tolerance 1e9: no brake on slack) and its
  fixed Q near the goal (goal_align_weight 0: no pull of the heading onto the goal).
  The paper's Np, Ts, Q, R, gamma,
  delta, network, learning rate and epochs are already the defaults. Kept from the project,
  because the paper leaves them open or docs/architecture.md requires them: the start-up hold until the barrier
  is trusted, the fallback when a solve fails, the slack on the barrier condition, the modified
  unicycle's a = 0.05 m, and goal_gain_radius (the paper's loop stops within e_ref of the
  controlled point and does not say what its fixed Q does there; without the gain the axle
  stalled 0.1-0.2 m short of the world's e_ref test, which would measure that artefact rather
  than the barrier). Without the safety monitor (robot_agent.safety_monitor) and without the
  hold's escape (robot_agent.hold_escape: the paper's robot stands still until it moves), which
  the paper does not have.
- scan_cbf: the same NMPC, detour and side bias as nmpc_lbf with the barrier computed from the
  scan's returns (robot_agent.scan_barrier), nothing learned, moving from the first scan; solved by
  IPOPT, as its rows were judged (so is no_barrier).
- dwa: a dynamic window approach on the scan (robot_agent.dwa), Nav2 DWB's TurtleBot3 defaults.
- no_barrier: the NMPC without the barrier condition and without a barrier (so no detour either)
  and without the local planner (which would steer round what the scans show): the plain NMPC,
  the floor that shows what the barrier is for. Nothing to learn, so it starts at once. Without
  the safety monitor and the hold's escape too (`no_barrier:safety_monitor=true` shows what the
  monitor alone does).

Every other method runs the safety monitor on its commands (robot_agent.safety_monitor).
"""

from __future__ import annotations

from typing import Any, Mapping

from robot_agent.controller_protocol import ControllerProtocol
from robot_agent.settings import ControllerSettings
from robot_agent.settings_cli import settings_from_overrides
from robot_agent.settings_error import SettingsError

METHODS: tuple[str, ...] = ("nmpc_lbf", "paper", "scan_cbf", "dwa", "no_barrier")
DEFAULT_METHOD = "nmpc_lbf"

#: Each method's base configuration as flat overrides of ControllerSettings().
_BASE: dict[str, dict[str, Any]] = {
    "nmpc_lbf": {},
    "paper": {
        "solver": "ipopt",
        "labeling": "paper",
        "samples_per_ray": 50,
        "ray_stride": 1,
        "optimizer": "adam",
        "batching": "full",
        "fit_check": False,
        "train_before_solve": True,
        "detour_angle": 0.0,
        "side_bias": 0.0,
        "planner": "none",
        "track_slots": 0,
        "slack_tolerance": 1e9,
        "goal_align_weight": 0.0,
        "stall_backup_s": 0.0,
        "safety_monitor": False,
        "hold_escape": False,
    },
    "scan_cbf": {"barrier_source": "scan", "solver": "ipopt"},
    "dwa": {},
    "no_barrier": {
        "solver": "ipopt",
        "barrier_source": "none",
        "barrier_condition": False,
        "detour_angle": 0.0,
        "planner": "none",
        "track_slots": 0,
        "safety_monitor": False,
        "hold_escape": False,
    },
}
assert tuple(_BASE) == METHODS


def check_method(method: str) -> str:
    """The method's name if it is one of METHODS, else SettingsError listing them."""
    if method not in METHODS:
        raise SettingsError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
    return method


def method_settings(method: str, overrides: Mapping[str, Any] | None = None) -> ControllerSettings:
    """The method's base settings with flat overrides (settings_from_overrides) on top.

    SettingsError for an unknown method (listing METHODS), an unknown setting or a bad value.
    """
    base = settings_from_overrides(_BASE[check_method(method)])
    return settings_from_overrides(dict(overrides or {}), base)


def build_controller(
    method: str,
    overrides: Mapping[str, Any] | None = None,
    goal: tuple[float, ...] | None = None,
    learner_process: bool = False,
) -> ControllerProtocol:
    """A controller for the method (Controller, or DwaController for dwa), built once per robot;
    a learned barrier learns in a process of its own with `learner_process` (the agent's way)."""
    settings = method_settings(method, overrides)
    if method == "dwa":
        from robot_agent.dwa_controller import DwaController

        return DwaController(settings, goal)
    from robot_agent.controller import Controller

    return Controller(settings, goal, learner_process)
