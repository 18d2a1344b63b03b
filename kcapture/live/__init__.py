"""The live path on the server: time alignment, the UDP collector, sinks, offline replay of
recordings through the same pipeline, and senders.
"""
