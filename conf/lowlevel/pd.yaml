# PD Position (fixed PD, PPO sets joint targets) (SPEC §4)
name: pd
