# PD Position & Kp (SPEC §4)
name: pd_kp
kp_scale_min: null     # the stiffness scale at action -1, in (0, 1); null: 0.1 [ours]
kp_scale_max: null     # the stiffness scale at action +1, > 1; null: 2 [ours]
