description: highway-fast-v0's road (3 lanes) at vehicles_density 2.0
env_id: highway-fast-v0
env: {vehicles_density: 2.0}
