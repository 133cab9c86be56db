# PD Integrated Velocity (SPEC §4)
name: pd_velocity
