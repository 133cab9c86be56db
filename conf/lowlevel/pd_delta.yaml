# PD Position Delta (SPEC §4)
name: pd_delta
max_delta: null        # the largest target step a high-level action sets, rad (or m); null: a quarter of each joint's range span [ours]
