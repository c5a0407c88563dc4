"""The package version (one place; ``ocbounce.__version__`` and the output manifests read it)."""

__version__ = "0.1.0"
