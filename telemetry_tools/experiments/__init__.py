"""Studies built from the parts: the closed-loop check."""
