"""The Zenoh side: the session (publishers, liveliness, queryables), the JSON messages of
the state keys, and the commands under ``cmd/`` with their payload schemas."""
