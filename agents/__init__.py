"""agents: see DESIGN.md §3."""
