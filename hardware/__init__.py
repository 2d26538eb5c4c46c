"""hardware: see DESIGN.md §3."""
