"""ResWorld Serve: shared conventions and the ``resworld`` command line."""

__version__ = "0.1.0"
