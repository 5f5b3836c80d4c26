"""World side: physics, the channel model and the world process."""
