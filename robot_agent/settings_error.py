"""The error of a bad controller setting, in a module of its own: the settings groups' modules
(nmpc_model, scan_barrier, dwa) raise it, and robot_agent.settings imports them."""


class SettingsError(ValueError):
    """An unknown setting or a value of the wrong kind; the message names the key."""
