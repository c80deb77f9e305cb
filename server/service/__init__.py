"""The collision service: the daemon, its request handlers, the hot path, the slow lane, the store, the live environment."""
