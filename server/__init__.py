"""The collision server: distance engine, scene state, store and daemon."""
