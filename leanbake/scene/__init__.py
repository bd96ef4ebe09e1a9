"""Scenes: scene files, presets, the planner, the incremental build and the asset check."""
