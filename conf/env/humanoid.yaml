# humanoid at sim_dt 0.002 s (500 Hz), one physics step per env step, no control cost (SPEC §3).
name: humanoid
episode_sim_steps: 1000  # 2 s (paper)
kp: 1.0                  # PD gain, normalized torque per rad (paper)
dampratio: 1.0           # Kd from critical damping at qpos0 (paper: MuJoCo dampratio = 1)
