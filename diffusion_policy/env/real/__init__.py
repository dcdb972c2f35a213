"""Real-cell hardware: UR10e controller, RealSense cameras, Arduino jaws, teleop, keyboard, real cell."""
