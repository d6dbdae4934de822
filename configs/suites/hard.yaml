# The hard closed-loop suite: stock-road traffic that a careless planner crashes in. A scenario is kept
# only if it discriminates (eval.scenarios.suite: expert <= 1 %, constant velocity >= 20 % collisions).
description: hazards and hard traffic on highway-env roads
scenarios: [dense, highway-v0, fast, cut-in, hard-brake, stopped-car, merge, trucks, lane-drop]
