description: highway-v0 as highway-env ships it (4 lanes, 50 vehicles, 40 s)
env_id: highway-v0
env: {}
