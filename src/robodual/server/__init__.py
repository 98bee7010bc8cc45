"""The policy server (server.py) and its light client (client.py, numpy + msgpack + websockets only)."""
