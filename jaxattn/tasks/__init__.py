"""Tasks: pure ``reset`` / ``step`` functions with a params dataclass."""
