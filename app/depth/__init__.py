"""Pointing in the robot's world: a depth frame aligned with the colour one, the camera's
intrinsics and optionally its transform to the robot, turned into each hand's landmarks in metres,
its pointing ray, the place on the table it points at, and the objects' 3D positions
(``docs/depth.md``)."""
