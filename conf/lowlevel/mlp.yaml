# EvoControl: alpha*PD + (1-alpha)*MLP(hl_action, obs) (SPEC §4)
name: mlp
