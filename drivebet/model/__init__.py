"""The planner models: VQ-BeT (``vqbet``: RVQ-VAE + MiniGPT + code/offset heads) and the MLP baseline
(``mlp``); their parts live in ``encoders``, ``rvq``, ``gpt`` and ``heads``, their hyperparameters
in ``config``. ``drivebet.checkpoint.build_model`` builds either from a run config."""
