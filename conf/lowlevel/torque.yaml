# direct torque held for 16 simulator steps (31.25 Hz) (SPEC §4)
name: torque
