"""The four outcomes of an episode (gymnasium's terminated vs truncated, plus the runner's own error)."""

SUCCESS = "success"  # every robot within e_ref of its goal, no collision
COLLIDED = "collision"  # at least one collision (robot-obstacle or robot-robot)
TIMEOUT = "timeout"  # the scenario's duration passed (or every unfinished robot stalled) first
ERROR = "error"  # the episode could not be run; its traceback is in the sweep's logs/
OUTCOMES = (SUCCESS, COLLIDED, TIMEOUT, ERROR)
