"""Experiments: random environments and the planner training env (issue 6), the Fig. 4 campaign, Table I timing."""
