"""The package version (a leaf module, so that every layer can import it)."""

__version__ = "0.1.0"
