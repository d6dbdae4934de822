"""VQ-BeT: RVQ-VAE codes of the future chunk, predicted by a causal MiniGPT's code and offset heads. ``config`` holds the run config, ``model`` the
module (``drivebet.model.registry``)."""
