"""evoctl: EvoControl (Holt et al., ICML 2025) bi-level controllers on MJX.

A slow high-level policy (PPO, 31.25 Hz) drives a fast low-level controller (500 Hz) that starts as a PD
controller and is annealed into a neural network trained by PGPE.
"""

__version__ = "0.1.0"
