"""camappo: robust MARL for AV on-ramp merging (CA-MAPPO) on a fast JAX simulator."""
__version__ = "0.1.0"
