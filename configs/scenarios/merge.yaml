description: merge-v0 as highway-env ships it (a ramp joins the right lane; its acceleration lane ends)
env_id: merge-v0
env: {}
