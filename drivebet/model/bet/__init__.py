"""BeT: k-means bins of the chunks, a MiniGPT's bin and per-bin offset heads. ``config`` holds the run config, ``model`` the
module (``drivebet.model.registry``)."""
