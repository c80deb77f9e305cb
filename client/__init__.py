"""Python client library of the collision server (and the `clearance` command)."""
