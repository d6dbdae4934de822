"""DiTFlow: a flow-matching diffusion transformer over the waypoints. ``config`` holds the run config, ``model`` the
module (``drivebet.model.registry``)."""
