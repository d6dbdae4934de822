"""The MLP regression baseline. ``config`` holds the run config, ``model`` the
module (``drivebet.model.registry``)."""
