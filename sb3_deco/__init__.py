from sb3_deco.version import __version__

__all__ = ["__version__"]
