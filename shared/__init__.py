"""Wire contract and runtime shared by every HRC service (messages, codec, keys, Zenoh, watchdog)."""
