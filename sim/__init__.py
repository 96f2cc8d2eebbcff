"""The simulated world (SAPIEN scene, renderers, pan-motor model): arrives with issue 3."""
