"""Robots: the bridge from a cocarry partner to real mobile bases over ROS 1
(:mod:`cocarry.robot.bridge`, ``cocarry robot run``), and a MuJoCo physics twin that speaks the
same topics (:mod:`cocarry.robot.twin_physics`, ``cocarry twin``) to test it on."""
