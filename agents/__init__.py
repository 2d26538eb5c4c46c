"""The learning layer: the search policy (`search`), grasping (`grasping`), evaluation and
reporting (`evaluation`), and the checkpoint format they share (`checkpoint`)."""
