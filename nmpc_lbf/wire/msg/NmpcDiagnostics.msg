# nmpc_lbf_msgs/msg/NmpcDiagnostics: one control step of one robot's NMPC-LBF loop.
# header.stamp is the stamp of the observation (scan) this step answered.
std_msgs/Header header
uint32 step
# phase: "learning" (start-up, robot held still), "navigating", "reached", "idle" (no goal)
string phase
# wall-clock timings of this step, milliseconds
float64 sample_ms
float64 train_ms
float64 solve_ms
float64 step_ms
# solver
string solver_status
bool solver_success
int32 solver_iterations
# barrier network quality on the newest samples
float64 barrier_loss
float64 barrier_accuracy
float64 false_safe_rate
float64 false_safe_rate_near
bool barrier_trusted
# age of the barrier used by the solver, seconds of simulation time since its training scan
float64 barrier_age_s
# barrier condition along the returned plan
float64 min_predicted_h
float64 max_slack
# fallback: "" (none), "shifted_plan", "brake" or "slack_brake"
string fallback
uint32 fallbacks_total
uint32 solver_failures_total
# distance of the axle centre (what the world judges) to the goal, metres
float64 goal_distance_m
# CPU time of the whole agent process (every thread: control, learning, messaging) from the
# start of the previous control step to the start of this one: the cost of one control cycle,
# milliseconds (0 on the first step)
float64 cpu_ms
# the safety monitor (robot_agent.safety_monitor) on this step's command: monitor_action ""
# (untouched), "slow" or "stop"; the factor it applied to v and w; the body's distance to the
# scan's nearest return, metres (0 with the monitor off); commands slowed or stopped so far
string monitor_action
float64 monitor_scale
float64 monitor_clearance_m
uint32 monitor_interventions_total
