"""Agent side: the pure control law and the agent process."""
