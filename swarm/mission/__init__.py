"""The mission: scenario files, groups and their goals, planning in the abstract space,
splits (auction or stochastic rule) and merges, and the faults a run injects."""
