"""ARBeT: an autoregressive transformer over directional-step BPE tokens. ``config`` holds the run config, ``model`` the
module (``drivebet.model.registry``)."""
