"""Driving commands: the model's three modes, in the index order of its outputs.

The released code decodes one trajectory per command and picks the commanded one;
``(right, left, straight)`` is that order (reference, planning head). The rule that
derives a command from a path is :func:`resworld.geometry.command_from_lateral`.
"""

COMMANDS = ("right", "left", "straight")
