"""`leanbake plan`, `build` and `check`: scenes and asset checks (issue 3)."""

COMMANDS: list = []
