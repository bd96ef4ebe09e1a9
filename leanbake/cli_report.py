"""`leanbake report` and `leanbake preview`: error against run time (issue 4)."""

COMMANDS: list = []
