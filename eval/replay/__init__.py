"""Log-replay closed loop: the planner drives a logged vehicle of any scene log (``eval.replay.world``)."""
