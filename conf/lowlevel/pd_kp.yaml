# PD Position & Kp (SPEC §4)
name: pd_kp
