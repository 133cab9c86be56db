# PD Position Delta (SPEC §4)
name: pd_delta
