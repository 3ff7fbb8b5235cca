"""composable-sql: maximum-entropy RL skills that can be stored, composed and transferred."""
__version__ = "0.1.0"
