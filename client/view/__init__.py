"""The live 3D view of a running server in the browser (`clearance view`, the [view] extra: viser).

A client of the server like any other: it reads the server's clouds
(``objects`` and ``cloud/<name>`` get), asks its own distance queries at its
rate (``with_poses``: the server answers where it posed the robot's link
clouds) from the joint states it hears on the control topics, and listens to
the controller's status, telemetry and goal. Only ``draw`` and ``app`` touch
viser; the rest is plain data, tested without a browser.
"""
