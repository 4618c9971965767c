"""QT-TDM in JAX: Transformer Dynamics Model + Q-Transformer planning (Kotb et al., RA-L 2024)."""

__version__ = "0.1.0"
