"""The rerun monitor: one drawing API for the monitor node and the demo (`recording.MonitorView`),
one blueprint (`blueprint`), the robot from its URDF (`robot3d`) and the scene from its
description (`scene3d`) in 3D, and ``impact view FILE.rrd`` (`view`). docs/monitor.md.

Importing the package imports no rerun and no pinocchio: the modules do when they draw.
"""
