"""The live view: the feed off the loop (feed.py), the Foxglove WebSocket server in its own process (server.py), and a
minimal ws-protocol client for the bench and the tests (client.py)."""
