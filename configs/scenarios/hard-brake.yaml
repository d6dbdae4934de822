description: the ego's leader (1.5-2.5 s ahead) brakes at 6-8 m/s^2 to a standstill or to 30 % of its speed
env_id: highway-fast-v0
env: {}
duration_s: 20.0
hard_brake:
  start_s: [3.0, 6.0]
  leader_gap_s: [1.5, 2.5]
  decel_mps2: [6.0, 8.0]
  final_fraction: [0.0, 0.3]
