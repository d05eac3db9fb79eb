"""ctt-rl: driving RL environments and a planner benchmark around CTT."""

__version__ = "0.1.0"
