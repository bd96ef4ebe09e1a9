"""`leanbake mix` and `leanbake combine`: bump layers (issue 3)."""

COMMANDS: list = []
