"""envs: see DESIGN.md §3."""
