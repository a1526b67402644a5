"""The controller's settings: `ControllerSettings`, the composition of every group's frozen
dataclass, with the paper's defaults written once.

Each group lives beside the module it configures: `NmpcSettings` (robot_agent.nmpc_model: the
optimal-control problem), `SamplingSettings` (sampling), `BarrierSettings` (barrier: the learning),
`ScanBarrierSettings` (scan_barrier: the scan_cbf method), `DwaSettings` (dwa: the dwa method),
`LocalPlannerSettings` (local_planner), `TrackerSettings` (tracker) and `SafetyMonitorSettings`
(safety_monitor). robot_agent.settings_cli
derives the command line, --help and the scenario's [agent] table from these dataclasses.

Leaf field names are unique across the groups, so a flat key names one field (the method groups'
names carry their prefix, scan_ and dwa_, for that reason).

SettingsError is in robot_agent.settings_error, not here: the groups' modules raise it, and this
module imports them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from robot_agent.barrier_settings import BarrierSettings
from robot_agent.dwa import DwaSettings
from robot_agent.local_planner import LocalPlannerSettings
from robot_agent.nmpc_model import NmpcSettings
from robot_agent.safety_monitor import SafetyMonitorSettings
from robot_agent.sampling import SamplingSettings
from robot_agent.scan_barrier import ScanBarrierSettings
from robot_agent.settings_error import SettingsError
from robot_agent.tracker import TrackerSettings

BarrierSource = Literal["learned", "scan", "none"]


@dataclass(frozen=True)
class ControllerSettings:
    """Everything one agent's controller needs: the NMPC, the sampling and the barrier learning."""

    nmpc: NmpcSettings = field(default_factory=NmpcSettings)
    sampling: SamplingSettings = field(default_factory=SamplingSettings)
    barrier: BarrierSettings = field(default_factory=BarrierSettings)
    scan_barrier: ScanBarrierSettings = field(default_factory=ScanBarrierSettings)
    dwa: DwaSettings = field(default_factory=DwaSettings)
    local_planner: LocalPlannerSettings = field(default_factory=LocalPlannerSettings)
    """Subgoals for the NMPC from the robot's own scans (robot_agent.local_planner); planner "none"
    heads straight for the goal as the paper does."""
    tracker: TrackerSettings = field(default_factory=TrackerSettings)
    """Moving obstacles from the robot's own scans (robot_agent.tracker), for the NMPC's track_slots."""
    monitor: SafetyMonitorSettings = field(default_factory=SafetyMonitorSettings)
    """The last check of every command against the raw scan (robot_agent.safety_monitor)."""
    barrier_source: BarrierSource = "learned"
    """The NMPC's barrier: learned, scan or none.
    "learned" is NMPC-LBF; "scan" is computed from this scan's returns.
    "scan" is the scan_cbf method's; "none" needs barrier_condition false; with either nothing is
    learned and the robot starts at once."""
    reached_radius: float = 0.05
    """Axle distance to the goal that counts as reached, m.
    Within it the robot stops and holds.
    It is below e_ref, so the world's e_ref test passes with margin."""
    goal_gain_radius: float = 0.4
    """Goal distance where Q's position weights grow, m.
    They grow as (radius / distance)^2 (0: off).
    The distance is the axle's; near the goal the quadratic cost pulls more weakly than turning
    costs, and a robot arriving sideways stalled short of its goal."""
    goal_gain_max: float = 16.0
    """Largest scale of the goal gain on Q.
    The gain scales Q's position weights."""
    goal_align_weight: float = 1.0
    """Weight pulling the heading onto the goal (0: off).
    It pulls onto the goal's bearing, within goal_align_radius.
    As Nav2 DWB's GoalAlign (the bearing's opposite when that is nearer and reversing is allowed):
    the look-ahead point's cost alone barely pays for turning onto a goal beside or behind the robot."""
    goal_align_radius: float = 0.6
    """Goal distance of goal_align_weight, m.
    The axle's distance to the goal within which it applies."""
    detour_angle: float = 0.9
    """Largest detour turn when the way is blocked, rad.
    The turn of the goal direction is clockwise (0: off).
    The right-hand rule without communication (as in Zhou et al., RA-L 2017): every robot passes
    obstacles and other robots on its right, so head-on pairs and crossings circulate."""
    detour_h_on: float = 0.15
    """Barrier value on the path that starts the detour.
    On the straight path; the detour is full at h <= 0."""
    detour_probe: float = 0.8
    """How far ahead the path's barrier is probed, m.
    The probe is along the straight path to the goal."""
    detour_release: float = 0.02
    """Per-step decay of the detour once the path clears.
    The decay keeps the detour from chattering."""
    stall_backup_s: float = 3.0
    """Stall time before backing up, s (0: off).
    How long a navigating robot may stand still.
    Nav2's BackUp recovery: with the axle moved less than 3 cm (or less than 0.3 m in 3 times this)
    and no moving track, it backs up stall_backup_distance, plans afresh and faces its subgoal 2 s."""
    stall_backup_distance: float = 0.3
    """How far the stall recovery backs up, m.
    It ends after 2 s in any case."""
    hold_escape: bool = True
    """Get out of the way of what closes on a robot in a hold.
    In a hold (barrier untrusted, at the goal, on a stale barrier's brake) a track or closing raw
    returns that would reach the robot standing still make it escape (robot_agent.hold_escape)."""
    lidar_offset: float = 0.0
    """x of the LiDAR in the base frame, m.
    The rays start there (TurtleBot3 Burger: -0.032).
    The ideal world's LiDAR is at the axle; the launcher passes the world's realism offset."""
    command_latency: float = 0.0
    """Delay from sending a command to the base acting, s.
    On tb3_burger 0.05 s. The solve starts from
    the odometry pose predicted to then with the commands already sent (0 and fresh odometry: none).
    The safety monitor counts it too, and at least one control period."""
    train_before_solve: bool = False
    """Train on the new scan, then solve (the paper's order).
    The latency is then the update plus the solve.
    False solves with the previous scan's barrier (age Ts) and trains after the command is out
    (Controller.learn), so the latency is the solve alone."""

    learner_waits: bool = True
    """Wait for the learner process's update after each command.
    Off: a step solves with the barrier it has and takes a late update at a later step, waiting after
    a command only when the next step's barrier would be past the age bar. More headroom for one
    agent with a core to spare, worse on a loaded CPU; lockstep needs it on to be exact."""

    def __post_init__(self) -> None:
        if not (self.goal_align_weight >= 0 and self.goal_align_radius >= 0):
            raise SettingsError("goal_align_weight and goal_align_radius must be >= 0")
        if not 0.0 <= self.command_latency <= 1.0:
            raise SettingsError(f"command_latency must be within 0..1 s, got {self.command_latency}")
        if not abs(self.lidar_offset) <= 0.1:
            raise SettingsError(f"lidar_offset must be within the robot (|x| <= 0.1 m), got {self.lidar_offset}")
        if self.barrier_source not in ("learned", "scan", "none"):
            raise SettingsError(f"barrier_source must be 'learned', 'scan' or 'none', got {self.barrier_source!r}")
        if self.barrier_source == "none" and self.nmpc.barrier_condition:
            raise SettingsError("barrier_source 'none' needs barrier_condition false (there is no barrier to keep)")


#: The dataclass groups of ControllerSettings; their leaf fields are flat settings too.
GROUPS = ("nmpc", "sampling", "barrier", "scan_barrier", "dwa", "local_planner", "tracker", "monitor")
