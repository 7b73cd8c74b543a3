"""Studies over many simulated trials: the admittance comparison (docs/admittance.md)."""
