"""Planning on the server's own checks: a robot's joint space, OMPL planners, certified shortcutting, timing.

``robot.PlanningRobot`` (limits, the TCP, the validity checker of a scene robot), ``planner.plan_path``
(OMPL's RRT-Connect / BIT* / RRT* over certified validity and motion checks, then shortcut),
``timing.parameterize`` (each straight segment timed within the joint limits by ruckig), ``solve`` the three
in one call (the ``.../plan`` queryable's and ``clearance plan``'s).
"""
