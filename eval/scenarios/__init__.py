"""The closed-loop scenario suite: scripted hazards inside highway-env traffic, one report per suite."""
