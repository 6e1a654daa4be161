"""Reference world models, their architecture registry and the safe checkpoint format."""
