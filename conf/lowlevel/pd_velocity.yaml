# PD Integrated Velocity (SPEC §4)
name: pd_velocity
max_velocity: null     # the largest target velocity, per s; null: one range span of each joint a second [ours]
