"""Tasks of the AgileX Piper (registered on import); none yet beyond Reach."""
