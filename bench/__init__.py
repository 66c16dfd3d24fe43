"""bench: improve large offline-trained robot policies through online interaction."""

__version__ = "0.1.0"
