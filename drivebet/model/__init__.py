"""The planner models. One package per kind (``vqbet``, ``mlp``, ``ditflow``, ``bet``, ``arbet``: its run config
and its module), registered in ``registry``, providing ``protocol``; the parts they share live beside them
(``encoders``, ``gpt``, ``attention``, ``heads``, ``rvq``, ``tokenizer``, ``pool``, ``dropout``, ``adaln``,
``kernels``), their hyperparameters in ``config``."""
