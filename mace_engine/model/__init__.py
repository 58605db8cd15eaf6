"""Networks that are trained per scene: the expert head (and, later, the gate)."""
