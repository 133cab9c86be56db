# safety_reacher (SPEC §3). Obstacle probability, threshold and penalty are [ours].
name: safety_reacher
episode_sim_steps: 1000
kp: 1.0
dampratio: 1.0
obstacle_prob: 0.25      # fraction of episodes with an obstacle, drawn per episode
force_threshold: 1.0     # N: a step whose obstacle contact force exceeds this is a violation
violation_penalty: 1.0   # reward subtracted per violating simulator step
