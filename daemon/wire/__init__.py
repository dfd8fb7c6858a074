"""The wire schema of the zenoh interface and of recordings: messages, topics."""
