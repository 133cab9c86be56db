# direct torque, PPO at every simulator step (500 Hz) (SPEC §4)
name: torque_500hz
