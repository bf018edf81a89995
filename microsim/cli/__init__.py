"""The command-line tools: `microsim` (main.py) and what both tools share (tool.py)."""
