"""The policy server (server.py; binding and exposure checks in net.py). The robot's client and
the wire format live in their own distribution, `robodual-client` (import `robodual_client`,
numpy + msgpack + websockets only), which the server imports, never the reverse."""
