"""Scorers Algorithm 1 can select with besides the decision model (scoring.DecisionScorer): rule-based baselines
(baselines.py) and the LiDAR SLAM stacks' own loop checks (stack_gates.py)."""
