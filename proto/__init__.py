"""Wire contract of clearance: key expressions, messages, codec, boundary checks (no Zenoh calls)."""
