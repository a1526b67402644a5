# nmpc_lbf_msgs/msg/WorldEvent: something that happened in the run.
# kind: "world_started", "collision", "goal_reached", "agent_up", "agent_down", "run_finished",
#       "bad_command"
std_msgs/Header header
string kind
string robot
# the other party of a collision: an obstacle id ("obstacle:3", "wall") or a robot name
string other
# where it happened (ground truth), metres
float64 x
float64 y
# free text: for run_finished the reason ("all_reached", "collided", "timeout", "stopped")
string detail
